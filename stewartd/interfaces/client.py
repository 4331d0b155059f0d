"""The client of the daemon's Unix socket (what ``stewartctl`` uses): ``call`` for one
request, ``Connection`` for several and for pushed messages.
"""


from __future__ import annotations

import os
import socket
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel

from stewartd.errors import StewartdError
from stewartd.interfaces.framing import (
    FrameDecoder,
    ProtocolError,
    encode_frame,
)


class DaemonNotRunning(StewartdError, ConnectionError):
    """Raised by the client when there is no socket at the path, or nothing listens on it."""


class DaemonRefused(StewartdError, RuntimeError):
    """Raised by the client for an error reply; carries the reply's ``code``, ``message`` and
    ``field``."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{code}: {field}: {message}" if field else f"{code}: {message}")


class DaemonPermissionDenied(StewartdError, PermissionError):
    """Raised by the client when the socket may not be opened (its mode and group), or when the
    daemon refuses a command with ``permission_denied``. Carries ``code`` (always
    ``permission_denied``), ``message`` and ``field`` like :class:`DaemonRefused`."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(message)


class DaemonTimeout(StewartdError, TimeoutError):
    """Raised by the client when the daemon does not answer within the timeout."""


class DaemonDisconnected(StewartdError, ConnectionError):
    """Raised by the client when the daemon closes the connection, or sends a frame that cannot
    be decoded."""



# ---------------------------------------------------------------------------------------------
# Client


def _raise_for(error: Mapping) -> None:
    code = str(error.get("code", "unknown"))
    message = str(error.get("message", ""))
    field_path = error.get("field")
    if code == "permission_denied":
        raise DaemonPermissionDenied(code, message, field_path)
    raise DaemonRefused(code, message, field_path)


class Connection:
    """A connection to the daemon for several requests and for pushed messages::

        with Connection("/run/stewartd/stewartd.sock") as conn:
            conn.request("subscribe", {"decimation": 10, "duration_s": 5.0})
            sample = conn.next_push(timeout_s=1.0)

    :meth:`request` sends one request and waits for its reply (pushed messages that arrive
    meanwhile are kept for :meth:`next_push`); :meth:`send` and :meth:`wait` do the two halves
    for pipelining. Errors as for :func:`call`.
    """

    def __init__(self, path: str | os.PathLike, timeout_s: float = 5.0, *,
                 max_frame_bytes: int = 1 << 24):
        self.path = os.fspath(path)
        self.timeout_s = timeout_s
        self._decoder = FrameDecoder(max_frame_bytes)
        self._replies: dict[int, dict] = {}
        self._outstanding: set[int] = set()
        self._pushes: deque[dict] = deque()
        self._connection_error: Mapping | None = None  # an id-less error: the daemon closes
        self._next_id = 1
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(timeout_s)
        try:
            self._sock.connect(self.path)
        except FileNotFoundError:
            self._sock.close()
            raise DaemonNotRunning(f"stewartd is not running (no socket at {self.path})") from None
        except ConnectionRefusedError:
            self._sock.close()
            raise DaemonNotRunning(
                f"stewartd is not running (nothing listening on the socket at {self.path})"
            ) from None
        except PermissionError:
            self._sock.close()
            raise DaemonPermissionDenied(
                "permission_denied",
                f"no permission to open {self.path} (is this user in the socket's group?)"
            ) from None
        except (TimeoutError, BlockingIOError):
            self._sock.close()
            raise DaemonTimeout(f"stewartd did not accept a connection on {self.path} "
                                f"within {timeout_s} s") from None
        except BaseException:
            self._sock.close()
            raise

    def send(self, cmd: str, args: Mapping | BaseModel | None = None) -> int:
        """Send one request; returns its id."""
        if isinstance(args, BaseModel):
            args = args.model_dump()
        request_id = self._next_id
        self._next_id += 1
        message: dict[str, Any] = {"id": request_id, "cmd": cmd}
        if args is not None:
            message["args"] = dict(args)
        try:
            self._sock.sendall(encode_frame(message))
        except TimeoutError:
            raise DaemonTimeout(f"stewartd did not take the {cmd} request "
                                f"within {self.timeout_s} s") from None
        except OSError as err:
            self._raise_parting_error()  # e.g. too_many_clients, sent before it closed
            raise DaemonDisconnected(f"stewartd closed the connection ({err})") from None
        self._outstanding.add(request_id)
        return request_id

    def wait(self, request_id: int, timeout_s: float | None = None) -> dict:
        """The result of request ``request_id``; raises for an error reply."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        try:
            while request_id not in self._replies:
                if self._connection_error is not None:
                    _raise_for(self._connection_error)
                self._receive(deadline, f"a reply to request {request_id}")
        finally:
            self._outstanding.discard(request_id)
        reply = self._replies.pop(request_id)
        if reply.get("ok") is True:
            result = reply.get("result")
            return dict(result) if isinstance(result, Mapping) else {}
        error = reply.get("error")
        _raise_for(error if isinstance(error, Mapping) else {"code": "bad_reply"})
        raise AssertionError("unreachable")  # pragma: no cover

    def request(self, cmd: str, args: Mapping | BaseModel | None = None,
                timeout_s: float | None = None) -> dict:
        """Send a request and return its result."""
        return self.wait(self.send(cmd, args), timeout_s)

    def next_push(self, timeout_s: float | None = None) -> dict:
        """The next message the daemon pushed (telemetry); raises :class:`DaemonTimeout` when none
        comes within the timeout."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while not self._pushes:
            if self._connection_error is not None:
                _raise_for(self._connection_error)
            self._receive(deadline, "a pushed message")
        return self._pushes.popleft()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Connection:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _receive(self, deadline: float, waiting_for: str) -> None:
        """Read once (until ``deadline``) and sort what arrived into replies and pushes."""
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise DaemonTimeout(f"stewartd sent no {waiting_for} within the timeout")
        self._sock.settimeout(remaining)
        try:
            data = self._sock.recv(65536)
        except TimeoutError:
            raise DaemonTimeout(f"stewartd sent no {waiting_for} within the timeout") from None
        except OSError as err:
            raise DaemonDisconnected(f"stewartd closed the connection ({err})") from None
        if not data:
            if self._connection_error is not None:  # and it said why
                _raise_for(self._connection_error)
            raise DaemonDisconnected("stewartd closed the connection")
        self._sort(data)

    def _sort(self, data: bytes) -> None:
        try:
            messages = self._decoder.feed(data)
        except ProtocolError as err:
            raise DaemonDisconnected(f"stewartd sent a bad frame ({err})") from None
        for message in messages:
            if "id" not in message:
                self._pushes.append(message)
                continue
            request_id = message["id"]
            if request_id is None:
                # about the connection, not a request: raised by wait() unless the reply it
                # waits for came first (the safety lane answers a stop, then says it closes)
                error = message.get("error")
                self._connection_error = error if isinstance(error, Mapping) else {"code": "bad_reply"}
            elif type(request_id) is int and request_id in self._outstanding:
                self._replies[request_id] = message
            # else: the late reply to a request whose wait timed out

    def _raise_parting_error(self) -> None:
        """After a failed send: raise the error the daemon sent before it closed, if it did."""
        try:
            self._sock.setblocking(False)
            while data := self._sock.recv(65536):
                self._sort(data)
        except OSError:
            pass
        if self._connection_error is not None:
            _raise_for(self._connection_error)


def call(path: str | os.PathLike, cmd: str, args: Mapping | BaseModel | None = None,
         timeout_s: float = 5.0) -> dict:
    """Send one request to the daemon at ``path`` and return its result.

    Raises :class:`DaemonNotRunning` (no socket, nothing listening), :class:`DaemonPermissionDenied`
    (the socket may not be opened, or a ``permission_denied`` reply), :class:`DaemonRefused` (any
    other error reply), :class:`DaemonTimeout` (no reply within ``timeout_s``, connecting
    included) and :class:`DaemonDisconnected` (the daemon closed the connection)."""
    deadline = time.monotonic() + timeout_s
    with Connection(path, timeout_s) as conn:
        return conn.request(cmd, args, max(0.0, deadline - time.monotonic()))
