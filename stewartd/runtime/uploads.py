"""Uploads: the pieces of a file a client sends for a later ``run`` on the same connection.

Kept in spool files of the daemon's own in shared memory (``shm.new_path("upload")``, 0600),
one per connection and name, bounded per connection (``MAX_UPLOADS_PER_CLIENT`` files,
``max_upload_bytes`` in all). Whoever serves the connection keeps its spool: the daemon for an
endpoint in its own process, the front-end process for the Unix socket on the realtime clock
(:mod:`stewartd.runtime.frontend`), which hands the finished ones over with the ``run`` that
names them. A ``run`` takes the finished uploads (:meth:`UploadSpool.take`): from then on the
planner owns the files and removes them; a connection that closes leaves its files to be
removed (:meth:`UploadSpool.drop` returns their paths).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from stewartd.interfaces.messages import CommandRefused
from stewartd.runtime import shm

#: uploads one connection may hold (files)
MAX_UPLOADS_PER_CLIENT = 4


@dataclass
class _Upload:
    path: str
    fd: int
    size: int = 0
    final: bool = False


class UploadSpool:
    """Every connection's uploads, by client id and name."""

    def __init__(self, max_upload_bytes: int):
        self.max_upload_bytes = max_upload_bytes
        self._uploads: dict[int, dict[str, _Upload]] = {}

    def add(self, client_id: int, args) -> dict:
        """Append one ``upload`` request's piece (an ``Upload`` model); the reply's map.
        Raises ``CommandRefused`` naming the field that is wrong (nothing is written then)."""
        mine = self._uploads.setdefault(client_id, {})
        up = mine.get(args.name)
        if up is None:
            if len(mine) >= MAX_UPLOADS_PER_CLIENT:
                raise CommandRefused("rejected", f"a connection may hold {MAX_UPLOADS_PER_CLIENT} "
                                     "uploads", "args.name")
            if args.offset != 0:
                raise CommandRefused("bad_args", f"a new upload starts at offset 0, not {args.offset}",
                                     "args.offset")
            path = shm.new_path("upload", suffix=".bin")
            fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW | os.O_CLOEXEC)
            up = mine[args.name] = _Upload(path, fd)
        if up.final:
            raise CommandRefused("rejected", f"upload {args.name[:60]!r} is complete already",
                                 "args.name")
        if args.offset != up.size:
            raise CommandRefused("bad_args", f"upload {args.name[:60]!r} continues at offset "
                                 f"{up.size}, not {args.offset}", "args.offset")
        total = sum(u.size for u in mine.values()) + len(args.data)
        if total > self.max_upload_bytes:
            raise CommandRefused("rejected", f"uploads on one connection are limited to "
                                 f"{self.max_upload_bytes} bytes (daemon.max_upload_bytes)",
                                 "args.data")
        if args.data:
            os.write(up.fd, args.data)
            up.size += len(args.data)
        up.final = args.final
        return {"name": args.name, "size": up.size, "final": up.final}

    def finished(self, client_id: int) -> tuple[tuple[str, str], ...]:
        """``(name, path)`` of the connection's finished uploads (they stay until taken)."""
        return tuple((name, up.path) for name, up in self._uploads.get(client_id, {}).items()
                     if up.final)

    def take(self, client_id: int, names) -> None:
        """A ``run`` took these finished uploads: their files are the planner's now."""
        mine = self._uploads.get(client_id, {})
        for name in names:
            up = mine.pop(name, None)
            if up is not None:
                os.close(up.fd)

    def drop(self, client_id: int) -> list[str]:
        """The connection is gone: its spool files' paths, to be removed (off the loop)."""
        uploads = self._uploads.pop(client_id, None) or {}
        for up in uploads.values():
            os.close(up.fd)
        return [up.path for up in uploads.values()]

    def close(self) -> None:
        """Remove every spool file now (the daemon or the front-end is stopping)."""
        for client_id in list(self._uploads):
            for path in self.drop(client_id):
                try:
                    os.unlink(path)
                except OSError:
                    pass
