"""The daemon: the control loop on a clock, the command socket served in the loop's slack.

Clocks:

* ``realtime``: one thread. Each cycle wakes at an absolute deadline (``clock_nanosleep`` with
  ``TIMER_ABSTIME`` on CLOCK_MONOTONIC through libc), runs :meth:`ControlLoop.cycle`, then
  serves the socket with what is left of the period (bounded: ``CommandServer.poll(budget)``),
  then sleeps to the next deadline. Overruns skip the missed cycles and keep the phase; they
  are counted, and the supervisor faults a streak. SCHED_FIFO, ``mlockall`` and CPU affinity
  are tried and what was granted is logged. The garbage collector is frozen and disabled in
  the loop (everything the cycle needs is allocated before it starts).
* ``lockstep``: the SIL board advances one period per cycle, as fast as the machine runs:
  for tests and rehearsals, with the same cycle and the same socket.

One thread means no GIL hand-off delays the loop (a second CPU-bound thread would cost up to
the interpreter's 5 ms switch interval); the price is that a request is handled between
cycles, with a per-cycle budget.

systemd: READY=1 after the first good cycles (STANDBY reached), WATCHDOG=1 from the loop every
half watchdog period, STOPPING=1 on SIGTERM, which parks the platform before exit.

Signals (:data:`STOP_SIGNALS`, :data:`NOTED_SIGNALS`): SIGTERM, SIGINT and SIGQUIT park the
platform, then the process exits 0; SIGHUP, SIGUSR1 and SIGUSR2 never end it: SIGUSR1 logs a
``summary`` now, SIGHUP and SIGUSR2 are logged as ``signal_ignored`` (the rig file is read at
start only; nothing is re-read). A handler only sets a flag; the loop acts on it in its slack
(``_after_cycle``), where the logging is. SIGABRT keeps its default (systemd's watchdog: a core
dump). The front-end and planning processes ignore all six (a terminal's SIGHUP, or a Ctrl-C,
goes to the whole process group; the daemon alone decides and closes them).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import signal
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from stewartd.control.trajectory import LegTrajectory
from stewartd.interfaces.endpoint import Deferred, Endpoint
from stewartd.interfaces.messages import CommandRefused, Encoded
from stewartd.interfaces.recording import FIELDS, TelemetryValueError, make_header
from stewartd.interfaces.tap import TelemetryTap, stream_rows
from stewartd.interfaces.udp_host import HostView
from stewartd.interfaces.unix_socket import CommandServer
from stewartd.runtime import shm
from stewartd.runtime.assembly import Assembly
from stewartd.runtime.loop import STATE_CODES, State
from stewartd.runtime.loop import CommandRefused as LoopRefused
from stewartd.runtime.supervisor import FAULT_CODES, CommandRejected, Fault, Reaction
from stewartd.runtime.uploads import UploadSpool

log = structlog.get_logger("stewartd")

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
#: signals that park the platform and then end the process
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGQUIT)
#: signals that never end the process: logged (SIGUSR1: a summary now), nothing else
NOTED_SIGNALS = (signal.SIGHUP, signal.SIGUSR1, signal.SIGUSR2)
#: what a noted signal's log line says
_NOTED = {
    signal.SIGHUP: "the rig file is read at start only: a change to it needs a restart "
                   "(systemctl restart stewartd; the daemon parks first)",
    signal.SIGUSR2: "SIGUSR2 has no action in stewartd",
}
_RELEASE_GUARD_NS = 400_000  # a release step only with this much of the period left
#: what the endpoints may not use of what is left of the period: the cycle's own work after
#: them (telemetry, a release step) and the wake-up's lateness (p99 70 us here, spikes more)
_SERVE_GUARD_S = 0.0003


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def sleep_until_ns(deadline_ns: int) -> None:
    """Absolute sleep on CLOCK_MONOTONIC (restarted after a signal)."""
    ts = _Timespec(deadline_ns // 1_000_000_000, deadline_ns % 1_000_000_000)
    while _libc.clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(ts), None) == 4:  # EINTR
        pass


def sd_notify(message: str) -> bool:
    """Send a notification to systemd if NOTIFY_SOCKET is set (no dependency on libsystemd)."""
    path = os.environ.get("NOTIFY_SOCKET")
    if not path:
        return False
    if path.startswith("@"):
        path = "\0" + path[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        try:
            s.sendto(message.encode(), path)
        except OSError:
            return False
    return True


class Histogram:
    """Fixed log-spaced bins from 1 us to 1 s: O(1) add, no allocation, percentiles."""

    def __init__(self, lo_s: float = 1e-6, hi_s: float = 1.0, bins: int = 240):
        self.edges = np.geomspace(lo_s, hi_s, bins + 1)
        self.counts = np.zeros(bins + 2, dtype=np.int64)
        self._k = bins / math.log(hi_s / lo_s)
        self._lo = lo_s
        self.n = 0
        self.max = 0.0

    def add(self, x: float) -> None:
        if x <= self._lo:
            i = 0
        else:
            i = min(int(math.log(x / self._lo) * self._k) + 1, len(self.counts) - 1)
        self.counts[i] += 1
        self.n += 1
        if x > self.max:
            self.max = x

    def percentile(self, q: float) -> float:
        """The upper edge of the bin holding the q-th percentile (at most 5.9 % above it, the
        bins' ratio), or the largest value added where that is lower: a percentile never
        exceeds the maximum (all zeros, as lateness in lockstep, give 0)."""
        if not self.n:
            return 0.0
        target = q / 100.0 * self.n
        c = np.cumsum(self.counts)
        i = int(np.searchsorted(c, target))
        edge = self._lo if i == 0 else self.edges[min(i, len(self.edges) - 1)]
        return float(min(edge, self.max))


@dataclass
class LoopStats:
    compute: Histogram
    lateness: Histogram
    #: the socket's share of a period (CommandServer.poll, all clients): what clients cost
    serve: Histogram = field(default_factory=Histogram)
    #: a host's sample, from its datagram's arrival to the end of the first cycle that wrote
    #: valve volts from it (the UDP host endpoints)
    host_latency: Histogram = field(default_factory=Histogram)
    missed_deadlines: int = 0
    streak: int = 0
    longest_streak: int = 0
    cycles: int = 0

    def as_dict(self) -> dict:
        return {"cycles": self.cycles, "missed_deadlines": self.missed_deadlines,
                "longest_overrun_streak": self.longest_streak,
                "compute_p50_s": self.compute.percentile(50), "compute_p99_s": self.compute.percentile(99),
                "compute_max_s": self.compute.max,
                "lateness_p50_s": self.lateness.percentile(50), "lateness_p99_s": self.lateness.percentile(99),
                "lateness_max_s": self.lateness.max,
                "serve_p50_s": self.serve.percentile(50), "serve_p99_s": self.serve.percentile(99),
                "serve_max_s": self.serve.max,
                "host_latency_p50_s": self.host_latency.percentile(50),
                "host_latency_p99_s": self.host_latency.percentile(99),
                "host_latency_max_s": self.host_latency.max, "host_samples": self.host_latency.n}


_dma_latency_fd: int | None = None


def try_realtime(priority: int, cpu: int | None) -> dict:
    got: dict[str, str | int] = {}
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        got["sched"] = f"SCHED_FIFO {priority}"
    except (PermissionError, OSError) as err:
        got["sched"] = f"SCHED_OTHER ({err.strerror or err})"
    try:
        # MCL_ONFAULT: pages are locked as they are first touched, not populated when mapped:
        # a plan or run record mapped from /dev/shm (megabytes) then costs a page fault per
        # few cycles instead of locking and filling every page inside one cycle
        MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
        if (_libc.mlockall(MCL_CURRENT) == 0  # what is mapped now: locked and populated
                and _libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0):
            got["mlockall"] = "current|future|onfault"
        elif _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:  # kernels before 4.4
            got["mlockall"] = "current|future"
        else:
            got["mlockall"] = f"refused ({os.strerror(ctypes.get_errno())})"
    except AttributeError:
        got["mlockall"] = "unavailable"
    # glibc malloc: never give memory back to the kernel and never serve a large block by its
    # own mmap. Under mlockall every page the heap gains is faulted, zeroed and locked, and
    # every page it returns is unlocked and freed, inside whichever cycle allocates or frees
    # (a 48 KB request, a status reply): a freed block now stays in the heap for the next one
    # (the realtime wiki's "memory for real-time applications"; M_TRIM_THRESHOLD -1,
    # M_MMAP_MAX -4)
    try:
        ok = _libc.mallopt(-1, 1 << 30) == 1 and _libc.mallopt(-4, 0) == 1
        got["malloc"] = "no trim, no mmap" if ok else "mallopt refused"
    except AttributeError:
        got["malloc"] = "not glibc"
    # PM QoS: no deep C-state while the daemon runs (what cyclictest does too): waking from
    # one costs the cycle tens of microseconds and slows the first microseconds after it.
    # The request holds while the file stays open (for the life of the process).
    global _dma_latency_fd
    try:
        _dma_latency_fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(_dma_latency_fd, (0).to_bytes(4, "little"))
        got["cpu_dma_latency"] = "0 us"
    except OSError as err:
        got["cpu_dma_latency"] = f"not set ({err.strerror})"
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            got["cpu"] = cpu
        except OSError as err:
            got["cpu"] = f"refused ({err.strerror})"
    return got


def _pose_si(pose) -> np.ndarray:
    """A pose at the edge (m, m, m, deg, deg, deg) in SI (m and rad)."""
    return np.array([*pose[:3], *(math.radians(a) for a in pose[3:])])


#: a read-only reply (status, stats, faults) is rebuilt at most this often (cycles)
SNAPSHOT_CYCLES = 10
_READ_ONLY = frozenset(("status", "stats", "faults"))
#: the commands that stream setpoints: one owner at a time (``Daemon._stream_rules``)
_STREAM = frozenset(("setpoint", "setpoint_lengths", "cue"))


@dataclass
class Subscription:
    decimation: int
    end_cycle: int | None  # the first cycle no longer sent (None: until the client leaves)
    endpoint: Endpoint  # the endpoint it came through
    permitted: bool = False  # its client may move the platform (the reserved slots' test)


def reserved_subscriptions(max_subscribers: int) -> int:
    """Telemetry subscriptions kept for users permitted to move the platform: a quarter, at
    least one (as the socket keeps a quarter of its connections), so that users without that
    permission, however many connections they hold, cannot keep an operator's ``record`` out."""
    return max(1, max_subscribers // 4)


def open_server(rig, socket_path: str) -> CommandServer:
    """The command socket with the limits and permissions of ``[daemon]``; taken before the
    board is opened (``stewartd`` start-up), it answers ``starting`` until a :class:`Daemon`
    takes it over. Raises ``ConfigError`` (an unknown user or group), ``SocketInUse``."""
    return CommandServer(socket_path, _starting, **server_options(rig))


def server_options(rig) -> dict:
    """CommandServer's mode, group, permissions and connection limits from ``[daemon]``.
    Raises ``ConfigError`` for a user or group this machine does not have."""
    from stewartd.rig.config import permitted_ids

    d = rig.daemon
    uids, gids = permitted_ids(rig, "daemon")
    return {"mode": d.socket_mode_bits, "group": d.socket_group, "permitted_uids": set(uids),
            "permitted_gids": set(gids), "max_clients": d.max_clients,
            "max_clients_per_uid": d.max_clients_per_uid, "idle_timeout_s": d.idle_timeout_s,
            "frame_timeout_s": d.frame_timeout_s, "lane_timeout_s": d.lane_timeout_s}


def _starting(cmd, args, peer):
    raise CommandRefused("starting", "stewartd is starting; try again in a moment")


class Daemon:
    def __init__(self, assembly: Assembly, endpoints: str | Endpoint | list[Endpoint],
                 clock: str = "realtime", config_text: str = ""):
        if clock == "lockstep" and not assembly.lockstep:
            raise ValueError(f"the lockstep clock drives a simulated board only; "
                             f"{assembly.board.name!r} runs on its own clock")
        self.assembly = assembly
        self.rig = rig = assembly.rig
        self.loop = loop = assembly.loop
        self.clock = clock
        self.config_text = config_text
        self.period_s = 1.0 / rig.loop.rate_hz
        self.stats = LoopStats(Histogram(), Histogram())
        d = rig.daemon
        if isinstance(endpoints, str):
            endpoints = [open_server(rig, endpoints)]
        elif isinstance(endpoints, Endpoint):
            endpoints = [endpoints]
        #: what the daemon serves in the slack, each polled with what is left of the budget
        self.endpoints: list[Endpoint] = list(endpoints)
        self._endpoints = {ep.name: ep for ep in self.endpoints}
        if len(self._endpoints) != len(self.endpoints):
            raise ValueError(f"endpoint names must differ: {[ep.name for ep in self.endpoints]}")
        for ep in self.endpoints:
            ep.set_handler(self.dispatch, on_internal_error=self._internal_error,
                           on_disconnect=self._disconnected)
        # the classical washout for cue commands, built now: its filters' discretisation (and
        # scipy's import) would take a cycle's budget many times over at the first cue
        from stewartd.control.cueing import PRESETS, ClassicalWashout

        self._host_arrival_ns: int | None = None  # a host sample's arrival, until its cycle
        self._washout = ClassicalWashout(rig.host.cueing or PRESETS[rig.host.cueing_preset],
                                         1.0 / rig.host.cueing_rate_hz)
        # the special-effect overlays on the cueing's poses ([host.effects]), at the same rate
        self._effects = None
        fx = rig.host.effects
        if fx.sines or fx.noises:
            from stewartd.control.effects import Effects

            self._effects = Effects(fx, 1.0 / rig.host.cueing_rate_hz)
        self.handlers = {"status": self._on_status, "faults": self._on_faults,
                          "stats": self._on_stats, "subscribe": self._subscribe,
                          "upload": self._upload, "setpoint": self._on_setpoint,
                          "setpoint_lengths": self._on_setpoint_lengths, "cue": self._on_cue,
                          "effect": self._on_effect,
                          "engage": self._on_engage, "park": self._on_park,
                          "stop": self._on_stop, "estop": self._on_estop,
                          "reset": self._on_reset, "move": self._on_move,
                          "run": self._start_run}
        self._first = 0  # the endpoint polled first this cycle (turns, so none starves)
        #: the uploads of the clients of endpoints that do not spool their own
        self.uploads = UploadSpool(d.max_upload_bytes)
        self._snapshots: dict[str, tuple] = {}  # read-only replies: name -> (key, encoded)
        self._commands = 0  # commands dispatched other than read-only ones
        #: releases large mappings (plans, run records) a bounded piece a cycle, in the slack
        # (the planner's own when it has one: its plans are queued there. Not ``or``: a
        # Releaser with nothing queued is falsy, and a second one here left every plan mapped)
        planner_releaser = getattr(loop.planner, "releaser", None)
        self.releaser = planner_releaser if planner_releaser is not None else shm.Releaser()
        self.priority, self.cpu = rig.loop.rt_priority, rig.loop.cpu
        self._stop = False
        self._stop_signal: int | None = None  # the signal that asked for the stop, if one did
        # noted signals: counted by the handler (the only writer), acted on by the loop up to
        # the count it has seen (so a signal arriving while the loop acts is never lost)
        self._raised = [0] * (max(NOTED_SIGNALS) + 1)
        self._seen = [0] * (max(NOTED_SIGNALS) + 1)
        self._raised_total = self._seen_total = 0
        self._ready_sent = False
        #: the profile being run: scenario, progress, its record in /dev/shm
        self._run: dict[str, Any] | None = None
        self.last_run: dict | None = None
        wd = os.environ.get("WATCHDOG_USEC")
        self._watchdog_every = max(1, int(int(wd) / 2e6 / self.period_s)) if wd else 0
        # telemetry: one preallocated block, filled only while someone subscribes
        self.tap = TelemetryTap(d.telemetry_block_cycles)
        self.subscriptions: dict[int, Subscription] = {}
        # log events: state changes, faults, a periodic summary (never one per cycle)
        self._last_state = loop.state
        self._last_fault: Fault | None = None
        self._summary_every = max(1, int(round(d.summary_interval_s / self.period_s)))
        self._waiting: dict[int, tuple] = {}  # plan ticket -> (deferred reply, command, run)
        self._last_compute_s = 0.0
        self._last_lateness_s = 0.0
        # the stream's owner: the peer whose setpoints the loop follows, and when it was last
        # heard from (monotonic s); others' setpoints are refused not_owner meanwhile
        self._owner = None
        self._owner_seen_s = 0.0
        self.not_owner = 0  #: setpoints refused because another peer holds the stream
        #: a host silent this long may be taken over by its own restart (same address and
        #: user, another port): a quarter of the host timeout
        self.takeover_s = rig.supervisor.host_timeout_s / 4
        self._host_engage = rig.host.allow_engage

    def _internal_error(self, cmd, exc, peer) -> None:
        try:
            text = f"{type(exc).__name__}: {str(exc)[:500]}"
        except Exception:  # noqa: BLE001 (an exception whose str() fails)
            text = type(exc).__name__
        log.error("internal_error", cmd=cmd, error=text, uid=peer.uid if peer else None,
                  exc_info=exc)

    def _disconnected(self, client_id: int) -> None:
        """A connection is gone: its uploads go (removed off the loop) and its subscription."""
        self.subscriptions.pop(client_id, None)
        paths = self.uploads.drop(client_id)
        if paths:
            self.loop.planner.discard(paths)

    def _status(self) -> dict:
        loop = self.loop
        out = loop.status()
        out["loop"] = self.stats.as_dict()
        out["run"] = ({"progress": self._run["k"] / self._run["n"], "scenario": self._run["name"],
                       "summarising": self._run["summary"] is not None}
                      if self._run is not None else None)
        out["last_run"] = self.last_run
        hosts = {ep.name: counters.as_dict() for ep in self.endpoints
                 if (counters := getattr(ep, "counters", None)) is not None}
        if hosts:
            out["hosts"] = hosts  # what each host endpoint received, dropped and answered
        return out

    def host_view(self):
        """What a host endpoint's replies report (``stewartd.interfaces.udp_host.HostView``):
        the state, the latched fault, the measured pose (m, rad) and leg lengths, NaN where
        the forward kinematics has not converged."""
        loop = self.loop
        fault = loop.fault
        return HostView(loop.state.value, (fault.code,) if fault is not None else (),
                        tuple(loop.pose_meas.tolist()), tuple(loop.y_m.tolist()),
                        fault.reaction.name.lower() if fault is not None else None)

    def _upload(self, args, peer) -> dict:
        """A piece of a file for a later ``run`` on this connection (an endpoint in this
        process; the front-end process keeps its own clients' uploads)."""
        return self.uploads.add(peer.client_id, args)

    # -- commands from the socket ------------------------------------------------------------

    def dispatch(self, cmd: str, args, peer) -> Mapping | Deferred:
        """The one dispatcher: every endpoint hands its validated command models here, so a
        command means the same whichever way it arrives. Refusals of the loop and of the
        supervisor become error replies; nothing moves for a refused command."""
        handler = self.handlers.get(cmd)
        if cmd not in _READ_ONLY:
            self._commands += 1  # a command may change what status says: no stale snapshot
        if handler is None:
            raise CommandRefused("unsupported", f"command {cmd} is not served by this daemon yet")
        if peer is not None and peer.host:  # (None: the front-end's read-only snapshots)
            self._host_rules(cmd)
        stream = cmd in _STREAM and peer is not None
        if stream:
            self._stream_rules(peer)
        try:
            result = handler(args, peer)
            if stream:
                self._owner = peer  # accepted: it holds the stream (until it ends)
            return result
        except LoopRefused as err:
            raise CommandRefused("refused", str(err)) from None
        except CommandRejected as err:
            raise CommandRefused("rejected", str(err)) from None
        except ValueError as err:  # trajectory refusals and the like: nothing moved
            raise CommandRefused("rejected", str(err)) from None

    def _host_rules(self, cmd: str) -> None:
        """What a host may not do, whichever protocol it speaks: clear an ESTOP or a fault whose
        reaction was stop or estop (only an operator on the Unix socket can), or engage unless
        the rig file allows it (``[host] allow_engage``)."""
        loop = self.loop
        if cmd == "reset":
            fault = loop.fault
            if loop.state is State.ESTOP or (fault is not None and fault.reaction >= Reaction.STOP):
                if loop.state is State.ESTOP:
                    what = "an emergency stop"
                else:
                    assert fault is not None  # not an estop: the test above took the fault
                    what = f"the fault {fault.code} (reaction {fault.reaction.name.lower()})"
                raise CommandRefused("not_permitted", f"a host may not clear {what}: an operator "
                                     "resets it with stewartctl reset")
        elif cmd == "engage" and not self._host_engage:
            raise CommandRefused("not_permitted", "engage from a host is off ([host] "
                                 "allow_engage = false): engage with stewartctl engage")

    def _stream_rules(self, peer) -> None:
        """One owner per stream: from its first accepted setpoint until the stream ends (park,
        stop, a move, a fault, the host timeout), another peer's setpoints are refused
        ``not_owner`` and touch nothing (not even the host watch). A host restarted on another
        port takes over when it is the owner's address and user and the owner has been silent
        for ``takeover_s`` (or its state is gone)."""
        owner = self._owner
        now = time.monotonic()
        if owner is None or not self.loop.streaming or owner.client_id == peer.client_id:
            self._owner_seen_s = now  # (the owner is set by dispatch once it is accepted)
            return
        ep = self._endpoints.get(owner.endpoint)
        gone = ep is not None and not ep.is_connected(owner.client_id)
        same = (peer.host and owner.host and peer.uid == owner.uid
                and peer.address.rpartition(":")[0] == owner.address.rpartition(":")[0])
        if same and (gone or now - self._owner_seen_s >= self.takeover_s):
            log.info("stream_taken_over", old=owner.address, new=peer.address, uid=peer.uid)
            self._owner, self._owner_seen_s = peer, now
            return
        self.not_owner += 1
        raise CommandRefused("not_owner", f"another {'host' if owner.host else 'client'} "
                             f"({owner.address or f'uid {owner.uid}'}) holds the stream: it "
                             "ends when that one parks, stops or times out")

    def _accepted(self, cmd: str, peer, ticket: int | None = None) -> Mapping | Deferred:
        log.info("command_accepted", cmd=cmd, uid=peer.uid, endpoint=peer.endpoint,
                 state=self.loop.state.value)
        if ticket is not None:  # being planned off the loop's thread: the reply comes with the plan
            return self._defer(ticket, cmd)
        return {"state": self.loop.state.value}

    def _snapshot(self, name: str, build) -> Encoded:
        """The reply of a read-only command, built and encoded at most once every
        SNAPSHOT_CYCLES cycles (and again after any other command, a state change or a new
        fault): a flood of status, stats or faults costs the envelope, not the 100-250 us of
        building one (measured under tools/fuzz_socket.py). A status is so at most 10 ms old;
        its time_s says when it was taken."""
        loop = self.loop
        key = (self.stats.cycles // SNAPSHOT_CYCLES, id(self.stats), self._commands,
               loop.state, loop.fault, len(loop.supervisor.history))
        cached = self._snapshots.get(name)
        if cached is None or cached[0] != key:
            cached = self._snapshots[name] = (key, Encoded(build()))
        return cached[1]

    def _on_status(self, args, peer):
        return self._snapshot("status", self._status)

    def _on_faults(self, args, peer):
        loop = self.loop
        return self._snapshot("faults", lambda: {
            "faults": [f.as_dict() for f in loop.supervisor.history],
            "latched": loop.fault.as_dict() if loop.fault else None})

    def _on_stats(self, args, peer):
        if not args.reset:
            return self._snapshot("stats", self.stats.as_dict)
        out = self.stats.as_dict()
        old = self.stats  # the overrun streak is the supervisor's input: it stays
        self.stats = LoopStats(Histogram(), Histogram(), streak=old.streak)
        log.info("stats_reset", uid=peer.uid)
        return out

    def _host_sample(self, peer) -> None:
        """Note when a host endpoint's datagram arrived (for the latency histogram)."""
        t = getattr(self._endpoints.get(peer.endpoint), "last_arrival_ns", None)
        if t is not None and self._host_arrival_ns is None:
            self._host_arrival_ns = t

    def _on_setpoint(self, args, peer):
        self.loop.setpoint(_pose_si(args.pose), interpolate=args.interpolate)
        self._host_sample(peer)
        return {"state": self.loop.state.value}  # streamed: no log event per setpoint

    def _on_setpoint_lengths(self, args, peer):
        self.loop.setpoint_lengths(args.lengths_m, interpolate=args.interpolate)
        self._host_sample(peer)
        return {"state": self.loop.state.value}

    def _on_cue(self, args, peer):
        """A cueing sample through the classical washout to an interpolated setpoint. The
        washout starts from rest whenever the platform is not being streamed to (a refused
        sample leaves it there: no cue builds up while nothing follows it)."""
        loop = self.loop
        if not loop.streaming:
            self._washout.reset()
        pose = self._washout.step(args.specific_force_m_s2, args.angular_rate_rad_s).copy()
        if self._effects is not None:
            pose += self._effects.step()  # the overlays, each limited and faded
        try:
            loop.setpoint(pose, interpolate=True)
        except BaseException:
            self._washout.reset()
            raise
        self._host_sample(peer)
        return {"state": loop.state.value, "pose": pose.tolist()}

    def _on_effect(self, args, peer):
        if self._effects is None:
            raise CommandRefused("rejected", "no special effects are configured ([host.effects])",
                                 "args.name")
        try:
            self._effects.set_enabled(args.name, args.enabled)
        except KeyError as err:
            raise CommandRefused("rejected", str(err.args[0]), "args.name") from None
        log.info("effect", name=args.name, enabled=args.enabled, uid=peer.uid)
        return {"effect": args.name, "enabled": args.enabled}

    def _on_engage(self, args, peer):
        return self._accepted("engage", peer, self.loop.engage())

    def _on_park(self, args, peer):
        return self._accepted("park", peer, self.loop.park())

    def _on_stop(self, args, peer):
        self.loop.stop()
        return self._accepted("stop", peer)

    def _on_estop(self, args, peer):
        self.loop.estop()
        return self._accepted("estop", peer)

    def _on_reset(self, args, peer):
        self.loop.reset()
        return self._accepted("reset", peer)

    def _on_move(self, args, peer):
        return self._accepted("move", peer, self.loop.move(_pose_si(args.pose), args.duration_s))

    def _defer(self, ticket: int, cmd: str, run=None) -> Deferred:
        d = Deferred(ticket)
        self._waiting[ticket] = (d, cmd, run)
        return d

    def _plans_answered(self) -> None:
        """Reply to the commands whose plans came back in this cycle."""
        loop = self.loop
        if loop.planner_lost is not None:
            log.error("planner_lost", reason=loop.planner_lost,
                      effect="plans are made in the loop from now on (tens of ms each); restart the daemon")
            loop.planner_lost = None
        for ticket, ok, message, samples, duration_s, info in loop.plans_done:
            entry = self._waiting.pop(ticket, None)
            if entry is None:  # the loop's own segments (engage, park, a fault's fade or park)
                if not ok and not message.startswith("cancelled"):
                    log.error("plan_refused", reason=message, state=loop.state.value)
                continue
            d, cmd, run = entry
            if ok and loop.trajectory is None:  # accepted, then cut short in the same cycle
                ok, message = False, "cancelled before it started (stop, fault or reset)"
            if ok and cmd in ("move", "run") and not self._endpoints[d.endpoint].is_connected(d.client_id):
                # whoever asked left before the answer (Ctrl-C, a timeout): do not start
                # moving for nobody; engage and park go on, they only bring it to rest
                loop.stop()  # (nothing pending now: it adds no answer of its own)
                log.info("command_abandoned", cmd=cmd, reason="the client left before the plan came back")
                continue
            if not ok:
                log.info("command_refused", cmd=cmd, reason=message)
                self._endpoints[d.endpoint].fail(d, "cancelled" if message.startswith("cancelled") else "rejected", message)
                continue
            if run is not None:
                if info:
                    run.update(info)
                self._begin_run(run)
                self._endpoints[d.endpoint].complete(
                    d, {"state": self.loop.state.value, "samples": samples, "duration_s": duration_s})
            else:
                self._endpoints[d.endpoint].complete(d, {"state": self.loop.state.value})
        self.loop.plans_done.clear()

    def _subscribe(self, args, peer) -> dict:
        endpoint = self._endpoints[peer.endpoint]
        permitted = endpoint.is_permitted(peer)
        if peer.client_id not in self.subscriptions:
            limit = self.rig.daemon.max_subscribers
            if len(self.subscriptions) >= limit:
                raise CommandRefused("too_many_subscribers", f"{len(self.subscriptions)} telemetry "
                                     f"subscriptions already (daemon.max_subscribers = {limit})")
            reserved = reserved_subscriptions(limit)
            others = sum(1 for sub in self.subscriptions.values() if not sub.permitted)
            if not permitted and others >= limit - reserved:
                raise CommandRefused(
                    "too_many_subscribers",
                    f"{others} telemetry subscriptions already held by users not permitted to move "
                    f"the platform: {reserved} of daemon.max_subscribers = {limit} are kept for "
                    f"permitted users (uid {peer.uid} is not one)")
        try:
            rows = stream_rows(self.tap.block_cycles, args.decimation)
        except TelemetryValueError as err:
            raise CommandRefused("bad_args", str(err), "args.decimation") from None
        if not self.subscriptions:
            self.tap.i = 0  # the first block holds only cycles from now on
        now = self.tap.blocks * self.tap.block_cycles + self.tap.i  # cycles the tap has stored
        end = None if args.duration_s is None else now + int(math.ceil(args.duration_s / self.period_s))
        self.subscriptions[peer.client_id] = Subscription(args.decimation, end, endpoint, permitted)
        endpoint.mark_busy(peer.client_id, True)
        meta = {"rig": self.rig.rig.name, "rate_hz": self.rig.loop.rate_hz,
                "decimation": args.decimation, "clock": self.clock,
                "state_codes": {s.value: c for s, c in STATE_CODES.items()},
                "fault_bits": list(FAULT_CODES)}
        log.info("subscribed", uid=peer.uid, decimation=args.decimation, duration_s=args.duration_s)
        return {"header": make_header(self.config_text, meta, tuple(FIELDS), rows)}

    def _publish(self) -> None:
        """A telemetry block is full: push it to each subscription (decimated), end those
        whose time is up, forget those whose client left."""
        first = (self.tap.blocks - 1) * self.tap.block_cycles  # cycle index of the block's start
        frames: dict[int, dict | None] = {}
        for cid, sub in list(self.subscriptions.items()):
            if sub.end_cycle is not None and first >= sub.end_cycle:
                sub.endpoint.push(cid, {"telemetry_end": {"reason": "duration"}})
                sub.endpoint.mark_busy(cid, False)
                del self.subscriptions[cid]
                continue
            if sub.decimation not in frames:
                frames[sub.decimation] = self.tap.frame(sub.decimation)
            frame = frames[sub.decimation]
            if frame is not None and not sub.endpoint.push(cid, {"telemetry": frame}):
                del self.subscriptions[cid]  # gone (or dropped for not reading)

    def _start_run(self, args, peer) -> dict | Deferred:
        """Run a scenario's profile (its plant overrides and faults are for SIL runs of
        ``stewartctl sim`` and are ignored here). Nothing of the request is parsed here: the
        scenario text is parsed and checked, the profile built (from this connection's finished
        uploads for a CSV) and planned, and a robust law designed for it, where plans are made
        (``ProfileRecipe``); the reply comes with the plan."""
        from stewartd.runtime.planner import ProfileRecipe, SpooledText

        spooled = self._endpoints[peer.endpoint].spooled_run(peer.client_id)
        if spooled is None:  # this daemon keeps the connection's uploads
            taken, text_file = self.uploads.finished(peer.client_id), None
        else:  # the endpoint keeps them (and maybe the text) in its own spool files
            taken, text_file = spooled
        recipe = ProfileRecipe(args.scenario if text_file is None else SpooledText(text_file),
                               self.rig.trajectory.ramp_s, args.duration_s,
                               tuple(self.loop.pose_cmd.tolist()), taken)
        # (refused at once if the loop is not at rest; the uploads stay for another try)
        ticket = self.loop.run(recipe, redesign=True)
        if spooled is None:  # the plan has them now (and removes them)
            self.uploads.take(peer.client_id, [name for name, _path in taken])
        log.info("command_accepted", cmd="run", uid=peer.uid, duration_s=args.duration_s)
        run = {"name": "request", "excited_axes": {}, "duration_s": args.duration_s}
        if ticket is not None:
            self.last_run = None
            return self._defer(ticket, "run", run)
        run.update(self.loop.last_plan_info or {})
        self._begin_run(run)
        traj = self.loop.trajectory
        assert isinstance(traj, LegTrajectory)  # planned inline: the loop follows it now
        return {"state": self.loop.state.value, "samples": len(traj), "duration_s": float(traj.t_s[-1])}

    def _begin_run(self, run: dict) -> None:
        """The profile starts: its record (t, command, measurement) goes to a file in shared
        memory, mapped (nothing allocated or touched now), summarised by the planner at the end."""
        from stewartd.runtime.planner import run_record

        traj = self.loop.trajectory
        assert isinstance(traj, LegTrajectory)  # a run's plan, taken
        n = len(traj)
        path, rec = run_record(n)
        self._run = {**run, "k": 0, "n": n, "t": traj.t_s, "path": path, "rec": rec,
                     "table": rec.array, "summary": None, "releasing": False}
        self.last_run = None
        log.info("run_started", scenario=run["name"], duration_s=run["duration_s"],
                 design=self.loop.controller.design.summary()["region"] if self.loop.controller.design else None)

    def _record_run(self, r: dict[str, Any]) -> None:
        """One cycle of the run's record (``r``: the run, ``self._run``)."""
        if r["releasing"]:  # the record is being unmapped, a piece a cycle
            return
        if r["summary"] is not None:  # finished: waiting for the planner's summary
            try:
                got = self.loop.planner.poll_summary()
            except ValueError as err:  # the planning process died: no summary, say why
                got = (r["summary"], {"scenario": r["name"], "axes": {}, "note": str(err)})
            if got is not None and got[0] == r["summary"]:
                self.last_run = got[1]
                self._run = None
                log.info("run_finished", scenario=r["name"], state=self.loop.state.value,
                         completed=got[1].get("completed"))
            return
        k = r["k"]
        if k < r["n"]:
            row = r["table"][k]
            row[0] = r["t"][k]
            row[1:7] = self.loop.pose_cmd
            row[7:13] = self.loop.pose_meas
            r["k"] = k + 1
        if r["k"] >= r["n"] or not self.loop.busy:
            # Unmapping a record of tens of MB of locked pages in one go cost 5-8 ms in the
            # cycle (and the plan's 178 MB, 40-65 ms): the releaser does it a piece a cycle, and
            # the summary is asked for once it is closed here (so that the planning process,
            # not this one, frees the file's pages when it is done with it)
            r["table"] = r["t"] = None
            r["releasing"] = True
            self.releaser.add(r.pop("rec"), on_closed=lambda _m, r=r: self._ask_summary(r))

    def _ask_summary(self, r: dict) -> None:
        r["releasing"] = False
        try:
            r["summary"] = self.loop.planner.summarise(r["path"], r["k"], r["name"], r["excited_axes"],
                                                       r["duration_s"], r["k"] >= r["n"])
        except ValueError as err:
            self.last_run = {"scenario": r["name"], "axes": {}, "note": str(err)}
            if self._run is r:
                self._run = None

    def _serve(self, budget_s: float) -> float:
        """Poll every endpoint within one budget, the first in turn (none starves); each gets
        what the ones before it left, and at least one step of its work. Returns the time used."""
        eps = self.endpoints
        if len(eps) == 1:
            return eps[0].poll(budget_s).elapsed_s
        t0 = time.perf_counter()
        n = len(eps)
        self._first = (self._first + 1) % n
        for i in range(n):
            left = budget_s - (time.perf_counter() - t0)
            eps[(self._first + i) % n].poll(max(left, 0.0))
        return time.perf_counter() - t0

    def request_stop(self, signum: int | None = None, _frame=None) -> None:
        """Park, then end the loop (SIGTERM, SIGINT, SIGQUIT; or a caller). A signal handler:
        it sets flags only, the loop logs and parks."""
        if not self._stop and signum is not None:
            self._stop_signal = signum
        self._stop = True

    def _note_signal(self, signum: int, _frame=None) -> None:
        """SIGHUP, SIGUSR1, SIGUSR2: counted; :meth:`_noted_signals` acts in the slack."""
        self._raised[signum] += 1
        self._raised_total += 1

    def _noted_signals(self) -> None:
        self._seen_total = self._raised_total
        for signum in NOTED_SIGNALS:
            raised = self._raised[signum]
            if raised == self._seen[signum]:
                continue
            self._seen[signum] = raised
            name = signal.Signals(signum).name
            if signum == signal.SIGUSR1:
                self._log_summary(signal=name)
            else:
                log.info("signal_ignored", signal=name, state=self.loop.state.value,
                         reason=_NOTED[signum])

    def _log_summary(self, **extra) -> None:
        loop = self.loop
        log.info("summary", state=loop.state.value, clients=sum(len(ep.peers) for ep in self.endpoints),
                 subscriptions=len(self.subscriptions), **extra, **self.stats.as_dict())

    def _at_rest(self) -> bool:
        """Nothing under control any more: valves at null (OFF, STANDBY, ESTOP, a stopped or
        parked fault)."""
        loop = self.loop
        return (loop.state in (State.OFF, State.STANDBY, State.ESTOP)
                or (loop.state is State.FAULT and not loop.regulating_fault))

    # -- the clock ------------------------------------------------------------------------------

    def _after_cycle(self) -> None:
        loop = self.loop
        if loop.plans_done:
            self._plans_answered()
        if self.subscriptions:
            if self.tap.store(loop.t_s, STATE_CODES[loop.state], self._last_compute_s,
                              self._last_lateness_s, loop.fault_mask, loop.pose_cmd, loop.y_setpoint,
                              loop.y_m, loop.y_dot, loop.pose_meas, loop.volts, loop.pressures_pa,
                              loop.link_error_counts):
                self._publish()
        if self._run is not None:
            self._record_run(self._run)
        if loop.state is not self._last_state:
            log.info("state", state=loop.state.value, previous=self._last_state.value, t_s=round(loop.t_s, 3))
            self._last_state = loop.state
        hist = loop.supervisor.history
        if hist and hist[-1] is not self._last_fault:
            f = hist[-1]
            self._last_fault = f
            log.warning("fault", code=f.code, reaction=f.reaction.name.lower(), message=f.message,
                        t_s=round(f.time_s, 3), state=loop.state.value)
        if self.stats.cycles % self._summary_every == 0:
            self._log_summary()
        if self._raised_total != self._seen_total:
            self._noted_signals()
        if not self._ready_sent and self.loop.state is State.STANDBY:
            self._ready_sent = True
            sd_notify("READY=1")
            log.info("ready", state=self.loop.state.value)
        if self._watchdog_every and self.stats.cycles % self._watchdog_every == 0:
            sd_notify("WATCHDOG=1")

    def run(self, max_cycles: int | None = None) -> int:
        for signum in STOP_SIGNALS:
            signal.signal(signum, self.request_stop)
        for signum in NOTED_SIGNALS:
            signal.signal(signum, self._note_signal)
        got = try_realtime(self.priority, self.cpu) if self.clock == "realtime" else {}
        log.info("loop_started", clock=self.clock, rate_hz=self.rig.loop.rate_hz, **got)
        for ep in self.endpoints:  # what a host sent while stewartd started is stale now
            discard = getattr(ep, "discard_queued", None)
            n = discard() if discard is not None else 0
            if n:
                log.info("host_datagrams_discarded", endpoint=ep.name, datagrams=n,
                         reason="queued while stewartd started")
        gc.collect()
        gc.freeze()
        gc.disable()
        period_ns = int(round(self.period_s * 1e9))
        board = self.loop.board
        st = self.stats
        next_ns = time.monotonic_ns()
        parking = False
        next_try = 0
        attempts = 0
        try:
            while True:
                if self._stop:
                    if not parking:
                        parking = True
                        sd_notify("STOPPING=1")
                        log.info("stopping", state=self.loop.state.value,
                                 signal=(signal.Signals(self._stop_signal).name
                                         if self._stop_signal is not None else None))
                    if self._at_rest():
                        log.info("stopped_at_rest", state=self.loop.state.value, park_attempts=attempts)
                        break
                    if st.cycles >= next_try and not self.loop.parking:
                        # bring it to rest; if that cannot start, hold and try again each second
                        attempts += 1
                        next_try = st.cycles + int(self.rig.loop.rate_hz)
                        try:
                            if self.loop.state in (State.ENGAGED, State.ENGAGING):
                                self.loop.park()
                            elif self.loop.regulating_fault:  # a hold or a fade: park it too
                                self.loop.park_from_fault()
                            log.info("park_on_stop", attempt=attempts, state=self.loop.state.value)
                        except (LoopRefused, ValueError) as err:
                            log.error("park_on_stop_refused", attempt=attempts, reason=str(err),
                                      effect="holding; trying again in 1 s")
                if max_cycles is not None and st.cycles >= max_cycles:
                    break
                wake = time.monotonic_ns()
                lateness = (wake - next_ns) / 1e9 if self.clock == "realtime" else 0.0
                t0 = time.perf_counter()
                self.loop.cycle(lateness, st.streak)
                compute = time.perf_counter() - t0
                if self._host_arrival_ns is not None:  # the cycle that followed a host's sample
                    st.host_latency.add((time.monotonic_ns() - self._host_arrival_ns) / 1e9)
                    self._host_arrival_ns = None
                st.compute.add(compute)
                st.lateness.add(max(lateness, 0.0))
                st.cycles += 1
                self._last_compute_s, self._last_lateness_s = compute, lateness
                if self.clock == "lockstep":
                    self.assembly.advance()
                    self._serve(0.0002)
                    self._after_cycle()
                    if len(self.releaser):
                        self.releaser.step(shm.DEFAULT_STEP_BYTES)
                    st = self.stats  # a stats reset replaces it
                    continue
                next_ns += period_ns
                now = time.monotonic_ns()
                slack = (next_ns - now) / 1e9
                # the endpoints get what is left of the period but the guard (the front-end
                # takes a command only when it fits; a stop always)
                st.serve.add(self._serve(max(0.0, slack - _SERVE_GUARD_S)))
                if self.assembly.lockstep:
                    self.assembly.advance()  # the simulated rig runs in real time too
                self._after_cycle()
                # one bounded piece of a large release (p99 ~150 us) when the slack allows it
                if len(self.releaser) and time.monotonic_ns() < next_ns - _RELEASE_GUARD_NS:
                    self.releaser.step(shm.DEFAULT_STEP_BYTES)
                st = self.stats  # a stats reset replaces it
                now = time.monotonic_ns()
                if now > next_ns:
                    skipped = (now - next_ns) // period_ns + 1
                    st.missed_deadlines += int(skipped)
                    st.streak += int(skipped)
                    st.longest_streak = max(st.longest_streak, st.streak)
                    next_ns += skipped * period_ns
                else:
                    st.streak = 0
                sleep_until_ns(next_ns)
        finally:
            gc.enable()
            self.loop.planner.close()
            if self._run is not None:  # a run cut short by the exit: its record goes too
                rec = self._run.pop("rec", None)
                self._run["table"] = self._run["t"] = None
                if rec is not None:
                    rec.close()
                try:
                    os.unlink(self._run["path"])
                except (OSError, KeyError):
                    pass
            self.releaser.close()  # what is left, at once: the loop has stopped
            self.uploads.close()
            for ep in self.endpoints:
                ep.close()
            board.close()
            log.info("loop_stopped", state=self.loop.state.value, **self.stats.as_dict())
        return 0
