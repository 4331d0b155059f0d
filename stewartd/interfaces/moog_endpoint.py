"""The Moog 6DOF2000E-compatible host mode (docs/moog-mode.md): the UDP host interface
speaking that motion base's Ethernet protocol, so existing host software (MCIS, for one)
drives stewartd unchanged.

Every 32-byte command datagram is answered with one 40-byte reply (latched fault word,
discrete I/O word, machine-state word, the six DOF feedback), as the base does at the host's
60 Hz. The command word is judged by the base's rules (:func:`stewartd.interfaces.moog.decide`:
engage only from idle, new positions only when engaged in DOF mode, ...) against stewartd's
state mapped onto the base's (:func:`moog.moog_state`); what it stands for goes to the daemon's
one dispatcher as the Unix socket's command models (``engage``, ``park``, ``reset``,
``estop``, ``setpoint`` interpolated over the host's period), the DOF through the configured
envelope (``[host.moog]``, :func:`moog.to_pose`) and the supervisor's checks like any other
setpoint. The protocol has no sequence numbers or timestamps, so the endpoint cannot tell a
duplicate or a late datagram: it counts what it can (malformed, foreign, refused words).

Bounds, allowlist and the request boundary are :class:`UdpHostEndpoint`'s.
"""

from __future__ import annotations

import math

from stewartd.interfaces import host_protocol as hp
from stewartd.interfaces import moog
from stewartd.interfaces.endpoint import PollStats
from stewartd.interfaces.messages import COMMANDS, CommandRefused, Setpoint
from stewartd.interfaces.udp_host import _REFUSAL_REASONS, UdpHostEndpoint, _Host
from stewartd.schema import MoogEnvelope


class MoogEndpoint(UdpHostEndpoint):
    """The Moog mode on ``(bind_address, port)``. The protocol has no authentication: what it
    rests on is the endpoint's (the kernel's allowlist filter of address and port, and on a
    loopback bind the sending socket's owner: ``UdpHostEndpoint``), and the dispatcher's host
    rules. The base's session (command mode, inhibit, disable) is the endpoint's, one for all
    hosts, as the real base has one: an inhibit holds whoever sent it, and a host restarted on
    a new port finds the mode it left."""

    kind = "moog"

    def __init__(self, bind_address: str = "127.0.0.1", port: int = 7800,
                 allow: tuple[str, ...] = ("127.0.0.1",), status_source=None,
                 max_datagrams_per_cycle: int = 16, max_delay_s: float = 0.1,
                 envelope: MoogEnvelope | None = None, **options):
        options.pop("key", None)  # no key in this protocol
        super().__init__(bind_address, port, allow, status_source, max_datagrams_per_cycle,
                         max_delay_s, **options)
        self.name = f"moog:{self.address[0]}:{self.address[1]}"
        self.envelope = envelope or MoogEnvelope()
        self.session = moog.MoogSession()  #: the base's session: one, whoever sends
        self.clamped = 0  #: commands with an axis clamped to the envelope's limits

    def _datagram(self, data, addr, host: _Host | None, arrival_ns: int, stats: PollStats) -> None:
        stats.requests += 1
        try:
            cmd = moog.decode_command(data)
        except moog.MoogProtocolError as err:  # not answered (docs/moog-mode.md)
            self.counters.count_malformed(err.reason)
            stats.errors += 1
            return
        host = self._seen(addr, host, arrival_ns)
        if host is None:
            return
        state, reaction, _ = self._view()
        session = self.session.observe(state)
        decision = moog.decide(cmd.word, moog.moog_state(state, reaction, session), session)
        self.session = session = decision.session
        action = decision.action
        if action is moog.Action.REFUSED:
            assert decision.reason is not None  # every refusal in the rules has its reason
            self.counters.count_refused(moog.REFUSAL_COUNTER.get(decision.reason, hp.Reason.REFUSED))
            stats.errors += 1
        elif action is not moog.Action.NONE:
            try:
                self._dispatch(action, cmd, host)
                self.counters.accepted += 1
            except moog.MoogProtocolError as err:  # beyond the envelope, with limits = refuse
                self.counters.count_refused(err.reason)
                stats.errors += 1
            except CommandRefused as err:
                self.counters.count_refused(_REFUSAL_REASONS.get(err.code, hp.Reason.REFUSED))
                stats.errors += 1
        else:
            self.counters.accepted += 1  # a word with nothing to do now is still taken
        self._moog_reply(host, self.session, stats)

    def _view(self):
        """(state, the latched fault's reaction, the daemon's HostView or None)."""
        view = self.status_source() if self.status_source is not None else None
        return (view.state, view.reaction, view) if view is not None else ("OFF", None, None)

    def _dispatch(self, action: moog.Action, cmd: moog.MoogCommand, host: _Host) -> None:
        if action is moog.Action.SETPOINT:
            pose, clamped = moog.to_pose(cmd.dof, self.envelope)
            if clamped:
                self.clamped += 1
            s, w, h, r, p, y = pose
            model = Setpoint(pose=(s, w, h, math.degrees(r), math.degrees(p), math.degrees(y)),
                             interpolate=True)
            assert self._handler is not None  # set_handler comes before serving
            self._handler("setpoint", model, host.peer)
            return
        name = action.value
        assert self._handler is not None  # set_handler comes before serving
        self._handler(name, COMMANDS[name](), host.peer)

    def _moog_reply(self, host: _Host, session: moog.MoogSession, stats: PollStats) -> None:
        state, reaction, view = self._view()
        session = session.observe(state)
        mstate = moog.moog_state(state, reaction, session)
        faults = view.faults if view is not None else ()
        dof = moog.to_dof(view.pose, self.envelope) if view is not None else (math.nan,) * 6
        if any(v != v for v in dof):  # not known (FK has not converged): the base's neutral
            dof = self.envelope.neutral()
        roll, pitch, heave, surge, yaw, lateral = dof
        reply = moog.MoogReply(moog.fault_word(faults, state), moog.discrete_io(state, reaction),
                               moog.machine_state_word(mstate, session.mode),
                               roll, pitch, heave, surge, yaw, lateral)
        data = moog.encode_reply(reply)
        try:
            self._sock.sendto(data, host.address)
        except OSError:
            return
        self.counters.replies += 1
        stats.bytes_out += len(data)
