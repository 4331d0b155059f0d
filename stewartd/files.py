"""Files an operator names (a CSV profile or host log to read; a CSV, recording, plot or JSON
report to write): regular files only, opened without ever blocking.

``open()`` of a FIFO waits for the other end (for ever, when there is none), so a FIFO given as
a CSV used to hang ``stewartctl``. :func:`open_regular` refuses what is not a regular file
before it opens it (``stat``), then opens with ``O_NONBLOCK`` (a FIFO put there in between is
refused at once: ``ENXIO`` for a writer without a reader, ``fstat`` for a reader) and checks
again what it opened. Importable from anywhere, like :mod:`stewartd.errors`.
"""

from __future__ import annotations

import errno
import os
import stat

from stewartd.errors import StewartdError

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


class NotRegularFile(StewartdError, OSError):
    """A path that is not a regular file where one was needed. An ``OSError``, so a caller's
    ``except OSError`` keeps it; ``strerror`` is the reason without the path, ``str()`` has
    both."""

    def __init__(self, path: str, mode: int):
        kind = next((name for test, name in _KINDS if test(mode)), "not a file")
        reason = f"not a regular file ({kind})"
        super().__init__(f"{path}: {reason}")
        self.strerror = reason
        self.path = path


def open_regular(path, mode: str = "r", **kwargs):
    """``open(path, mode, **kwargs)`` for a regular file only (``mode`` one of ``r``, ``rb``,
    ``w``, ``wb``; ``w`` creates or truncates): :class:`NotRegularFile` for a FIFO, a directory,
    a device or a socket, never blocking on one; other failures are ``open``'s ``OSError``."""
    if mode not in ("r", "rb", "w", "wb"):
        raise ValueError(f"open_regular: mode {mode!r}")
    name = os.fspath(path)
    write = mode.startswith("w")
    try:
        st = os.stat(name)
    except FileNotFoundError:
        if not write:
            raise
    else:
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(str(name), st.st_mode)
    flags = ((os.O_WRONLY | os.O_CREAT) if write else os.O_RDONLY) | os.O_NONBLOCK | os.O_CLOEXEC | os.O_NOCTTY
    try:
        fd = os.open(name, flags, 0o666)
    except OSError as err:
        if err.errno == errno.ENXIO:  # a FIFO without a reader, made since the stat
            raise NotRegularFile(str(name), stat.S_IFIFO) from None
        raise
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile(str(name), st.st_mode)
        os.set_blocking(fd, True)
        if write:
            os.ftruncate(fd, 0)
        return os.fdopen(fd, mode, **kwargs)
    except BaseException:
        os.close(fd)
        raise
