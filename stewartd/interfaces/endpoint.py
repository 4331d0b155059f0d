"""The endpoint interface: what the daemon serves in the loop's slack, one or many.

An endpoint is a transport (the Unix socket today, the UDP host interface next) that turns
bytes into validated command models (:mod:`stewartd.interfaces.messages`) and hands them to one
handler, the daemon's dispatcher, with the :class:`Peer` who sent them; it sends back what the
handler returns. Everything a client can do to an endpoint is bounded by the endpoint (parsing,
cost per poll, memory, connections), and its permission model is the transport's: who may
move the platform (``is_permitted``). A command means the same whichever way it arrives.
"""

from __future__ import annotations

import itertools
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import ClassVar

from stewartd.interfaces.messages import Command, Encoded

_client_ids = itertools.count(1)


def new_client_id() -> int:
    """A client id no endpoint of this process has given (the daemon keys per-client state,
    subscriptions and uploads, by it, whichever endpoint the client came through)."""
    return next(_client_ids)


def uid_permission(permitted_uids=(), permitted_gids=(), allow_root: bool = True,
                   allow_own_uid: bool = True):
    """The Unix socket's permission rule for a bare uid (a UDP host's socket owner, from the
    kernel's table): root, the daemon's own user, a permitted user, or a member of a permitted
    group (primary or supplementary, from the user and group databases, asked once per uid)."""
    import os
    import pwd

    uids, gids, own = frozenset(permitted_uids), frozenset(permitted_gids), os.geteuid()
    known: dict[int, bool] = {}

    def permits(uid: int) -> bool:
        verdict = known.get(uid)
        if verdict is None:
            if (allow_root and uid == 0) or (allow_own_uid and uid == own) or uid in uids:
                verdict = True
            elif not gids:
                verdict = False
            else:
                try:
                    entry = pwd.getpwuid(uid)
                    groups = set(os.getgrouplist(entry.pw_name, entry.pw_gid))
                except (KeyError, OSError):
                    groups = set()
                verdict = bool(groups & gids)
            if len(known) < 1024:
                known[uid] = verdict
        return verdict

    return permits


@dataclass(frozen=True)
class Peer:
    """Who is at the other end of a connection, from the kernel at accept."""

    client_id: int
    pid: int
    uid: int
    gid: int
    groups: frozenset[int] = frozenset()
    endpoint: str = ""  #: the name of the endpoint it came through
    #: a host of a UDP host endpoint (the dispatcher's host rules: stream owner, no reset of
    #: an ESTOP or a stop fault, engage only where the rig file allows it)
    host: bool = False
    address: str = ""  #: a host's ADDRESS:PORT


@dataclass
class PollStats:
    """What one :meth:`CommandServer.poll` did."""

    accepted: int = 0  #: connections accepted into a regular slot
    rejected: int = 0  #: connections refused (over the limits, and not a stop or an estop)
    laned: int = 0  #: connections over the limits taken into the safety lane
    requests: int = 0  #: frames dispatched (replied to, well-formed or not)
    errors: int = 0  #: error replies queued (refusals included)
    dropped: int = 0  #: connections the server closed (bad frame, output overflow, timeouts)
    disconnected: int = 0  #: connections the peer closed (or reset)
    timeouts: int = 0  #: connections closed for idling or for a frame that did not arrive whole
    internal_errors: int = 0  #: exceptions caught at the request boundary
    bytes_in: int = 0
    bytes_out: int = 0
    elapsed_s: float = 0.0


class Deferred:
    """What a handler returns when its answer comes later (a motion being planned off the
    loop's thread): the server sends nothing now and fills in who asked; the daemon answers
    with :meth:`CommandServer.complete` or :meth:`CommandServer.fail`. The client just waits
    for its reply, as for any other request."""

    __slots__ = ("key", "client_id", "request_id", "cmd", "endpoint")

    def __init__(self, key=None):
        self.key = key
        self.endpoint: str | None = None  #: the endpoint that owes the answer
        self.client_id: int | None = None
        self.request_id: int | None = None
        self.cmd: str | None = None



#: the daemon's dispatch: (command, its arguments, who asks) -> the reply's map (or one
#: already encoded), a Deferred, or None
Handler = Callable[[str, Command, Peer], "Mapping | Encoded | Deferred | None"]


class Endpoint(ABC):
    """One transport the daemon serves. Not thread-safe: the loop's thread calls it."""

    kind: ClassVar[str] = "abstract"
    name: str  #: unique among the daemon's endpoints (``unix:/run/stewartd/stewartd.sock``)

    @abstractmethod
    def set_handler(self, handler: Handler, *, on_internal_error=None, on_disconnect=None) -> None:
        """The dispatcher, and the callbacks for an exception at the request boundary and for
        a client that has gone (``on_disconnect(client_id)``)."""

    @abstractmethod
    def poll(self, budget_s: float) -> PollStats:
        """Do the transport's work within ``budget_s`` (bounded however much is waiting), never
        blocking and never raising for anything a client sent."""

    @property
    @abstractmethod
    def peers(self) -> list[Peer]:
        """The clients connected now."""

    @abstractmethod
    def is_connected(self, client_id: int) -> bool: ...

    @abstractmethod
    def is_permitted(self, peer: Peer) -> bool:
        """Whether ``peer`` may run a command that moves the platform (the transport's rule)."""

    @abstractmethod
    def mark_busy(self, client_id: int, busy: bool) -> None:
        """A client the daemon serves on its own (a subscription) is not timed out meanwhile."""

    @abstractmethod
    def push(self, client_id: int, obj: Mapping) -> bool:
        """An unsolicited message; False when the client has gone."""

    @abstractmethod
    def complete(self, deferred: Deferred, result: Mapping) -> bool:
        """The answer to a deferred request; False when its client has gone."""

    @abstractmethod
    def fail(self, deferred: Deferred, code: str, message: str, field: str | None = None) -> bool:
        """The refusal of a deferred request."""

    def spooled_run(self, client_id: int) -> tuple[tuple[tuple[str, str], ...], str | None] | None:
        """What an endpoint that keeps its clients' files itself (the front-end process) hands
        over with the ``run`` being dispatched: the finished uploads ``(name, path)`` and the
        spool file holding the scenario text (``None``: the text is in the request). ``None``:
        the daemon keeps this endpoint's uploads, and the text is in the request."""
        return None

    @abstractmethod
    def close(self) -> None: ...
