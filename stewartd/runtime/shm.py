"""Large arrays in shared memory (a plan, a run's record) mapped by the loop, and their release
spread over the loop's cycles.

Why: the daemon runs under ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``, so every page
of a mapped plan (600 s x 1000 Hz x 37 float64 = 178 MB) is locked as the loop first touches
it. Dropping such a mapping in one call costs tens of milliseconds (``tools/bench_release.py``,
2-CPU VM, SCHED_FIFO): ~40-65 ms for the plan, of which the larger part is not the unmapping
but freeing the file's pages (when the plan's file is unlinked before the unmap, the last unmap
frees them: ~30-40 ms even when 2 % of it was touched, about as much unlocked), and ~5-8 ms for
a run's 62 MB record (munmap of locked pages; ~4 ms unlocked). Inside a 1 kHz cycle that is a
streak of missed deadlines, a fault by itself.

So the release is done in bounded pieces by a :class:`Releaser`, one :meth:`Releaser.step` in
the slack of a cycle, each piece at most ``max_bytes`` of one kind of work:

1. *unmap* pieces: ``madvise(MADV_DONTNEED_LOCKED)`` of the next chunk of the mapping (Linux
   5.18+; ~130-160 us a MiB here), or on an older kernel ``munlock`` (libc) then
   ``madvise(MADV_DONTNEED)`` (~200-240 us a MiB, about half each; plain DONTNEED is refused
   on locked pages, EINVAL, hence the munlock first). The mapping is ``MAP_SHARED``, so
   this only drops the page-table entries; the data stays in the file (a page touched again is
   faulted back in, unchanged, and locked again). Each advice starts at the 2 MiB block its
   chunk starts in, so that every block is covered whole by one call: the kernel
   (``CONFIG_PT_RECLAIM``, 6.14+) then frees the emptied page tables too, which the close
   would otherwise free (~150 us for 178 MB).
2. one *close* piece: the array view is deleted and the mmap closed; nothing is mapped any more,
   so ``munmap`` is cheap (~40-90 us). Python's mmap refuses to close while a view of it is
   still alive (``BufferError``; the array is made with ``np.frombuffer``, whose memoryview
   holds the export): the mapping then stays as it is (valid, readable) and is retried later,
   so a view kept by mistake never reads unmapped or freed memory.
3. *free* pieces (``discard``: the file's contents are needed by nobody, a plan): the file is
   shortened from its end by ``max_bytes // FREE_DIVISOR`` at a time (``ftruncate``, which
   frees those pages: ~220 us a MiB, with a longer tail), then closed and unlinked (an empty
   file: cheap). Only after the mapping is closed, so nothing can touch a page beyond the end
   of the file.

A file kept for someone else (a run's record, read by the planning process for its summary;
or a plan the planning process is to unlink, so that the pages are freed in that process, not
in the loop's) is not discarded: its pages are freed by whoever drops the file last. Hand it
over only once this process has closed it (``on_closed``, or :attr:`MappedArray.closed`), so
that this process is never the last holder.

``msync`` is not needed: ``/dev/shm`` is tmpfs (shmem) with nothing to write back, and a
``MAP_SHARED`` page is the file's page, seen at once by any other mapping or ``read`` of the
file, on any file system. (msync matters only for durability on a disk, which a record in
shared memory does not have; on tmpfs it costs ~25 us for 62 MB and does nothing.)

Files: ``stewartd-{pid}-{kind}-{random}.npy`` in :func:`shm_dir`, created ``O_EXCL`` with mode
0600 (:func:`new_path`); the pid is the creating process's, so :func:`remove_stale` can remove
what a dead process left behind.

No logging and no allocation of note in :meth:`Releaser.step`: the syscalls and a few integers.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import mmap
import os
import re
import secrets
import stat
import tempfile
import time
from collections import deque

import numpy as np
from numpy.lib import format as npy_format

KINDS = ("plan", "run", "upload")
PAGE = mmap.PAGESIZE
DEFAULT_STEP_BYTES = 256 << 10
"""The byte bound of one :meth:`Releaser.step`: with 256 KiB an unmap piece took p50 50-60 us,
p99 110-150 us (munlock + DONTNEED: p50 70-85, p99 160-195), a free piece (64 KiB) p50 ~36 us,
p99 120-190 us, the close 40-90 us, at SCHED_FIFO under mlockall on the 2-CPU VM of
``tools/bench_release.py`` (maxima of a few ms: the VM's steal). A 178 MB plan then takes
~3400 steps (~700 without the free pieces), a 62 MB record ~240."""
FREE_DIVISOR = 4
"""A free piece (``ftruncate``) is at most ``max_bytes // FREE_DIVISOR``: freeing pages costs
about as much a byte as unmapping them, but its tail is longer (the per-CPU page lists going
back to the allocator in batches): at 256 KiB its p99 was ~280-380 us, at 64 KiB 70-190 us."""
OLD_NAMING_MIN_AGE_S = 600.0

# (the random part: new_path's hex, or tempfile.mkstemp's letters, digits and underscores)
_NAME = re.compile(r"^stewartd-(\d+)-(plan|run|upload)-[A-Za-z0-9_]+\.(npy|bin)$")
_OLD_NAME = re.compile(r"^stewartd-(run|plan)-.+\.npy$")

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_munlock = _libc.munlock
_munlock.argtypes = (ctypes.c_void_p, ctypes.c_size_t)
_munlock.restype = ctypes.c_int
_MADV_DONTNEED = getattr(mmap, "MADV_DONTNEED", 4)
_MADV_DONTNEED_LOCKED = getattr(mmap, "MADV_DONTNEED_LOCKED", 24)  # Linux 5.18 (not in 3.11)
_PMD = 2 << 20  # what one page-table page maps (x86-64, arm64 with 4 KiB pages)


def shm_dir() -> str:
    """``/dev/shm`` when it is a writable directory, else the temporary directory."""
    if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK):
        return "/dev/shm"
    return tempfile.gettempdir()


def new_path(kind: str, directory: str | None = None, suffix: str = ".npy") -> str:
    """A new empty file ``stewartd-{pid}-{kind}-{random}.npy`` (``O_EXCL``, mode 0600) in
    ``directory`` (default :func:`shm_dir`); ``suffix`` ``.bin`` for a spool that is not an
    array (an upload)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    if suffix not in (".npy", ".bin"):
        raise ValueError(f"suffix must be .npy or .bin, not {suffix!r}")
    directory = shm_dir() if directory is None else directory
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
    while True:
        name = f"stewartd-{os.getpid()}-{kind}-{secrets.token_hex(8)}{suffix}"
        path = os.path.join(directory, name)
        try:
            os.close(os.open(path, flags, 0o600))
        except FileExistsError:  # pragma: no cover (64 random bits)
            continue
        return path


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it runs
        return True
    return True


def descendants(pid: int) -> set[int]:
    """``pid`` and every process below it (the daemon's front-end and planning process), from
    ``/proc``: what tools and tests look at when they ask which files the daemon's processes
    hold."""
    parents: dict[int, int] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat") as fh:
                    parents[int(name)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        for child, parent in parents.items():
            if parent == p and child not in out:
                out.add(child)
                todo.append(child)
    return out


def _held_by_any_process(directory: str) -> set[str]:
    """Paths under ``directory`` that some process we can inspect has open or mapped."""
    held: set[str] = set()
    prefix = os.path.join(os.path.realpath(directory), "stewartd-")
    for pid in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/maps") as fh:
                for line in fh:
                    i = line.find(prefix)
                    if i >= 0:
                        held.add(line[i:].rstrip("\n").removesuffix(" (deleted)"))
            for fd in os.listdir(f"/proc/{pid}/fd"):
                try:
                    target = os.readlink(f"/proc/{pid}/fd/{fd}")
                except OSError:
                    continue
                if target.startswith(prefix):
                    held.add(target.removesuffix(" (deleted)"))
        except OSError:  # gone, or not ours to read
            continue
    return held


def remove_stale(directory: str | None = None, now: float | None = None) -> list[str]:
    """Remove what dead processes left in ``directory`` (default :func:`shm_dir`); returns the
    paths removed. Only regular files owned by this uid, never through a symlink:

    * ``stewartd-{pid}-{kind}-{random}.npy`` (or ``.bin``: the daemon's upload spools), kind
      plan, run or upload: removed when ``pid`` is not a running process
      (``os.kill(pid, 0)`` raises ProcessLookupError; PermissionError means it runs). A pid
      reused since keeps its file until that process ends too (the safe side).
    * the old naming ``stewartd-run-*.npy`` / ``stewartd-plan-*.npy`` (no pid): removed when
      modified more than :data:`OLD_NAMING_MIN_AGE_S` (10 min) ago *and* no process that this
      one can inspect (``/proc/*/maps``, ``/proc/*/fd``) has it mapped or open. The age covers
      a file between its writer's close and its reader's map; the /proc check covers a long run
      whose record is older than that.

    Anything else is left alone."""
    directory = shm_dir() if directory is None else directory
    now = time.time() if now is None else now
    uid = os.getuid()
    removed: list[str] = []
    old: list[tuple[str, str]] = []
    old_stat: dict[str, os.stat_result] = {}
    try:
        entries = list(os.scandir(directory))
    except OSError:
        return removed
    for entry in entries:
        m = _NAME.match(entry.name)
        is_old = m is None and _OLD_NAME.match(entry.name) is not None
        if m is None and not is_old:
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_uid != uid:
            continue
        if is_old:
            if now - st.st_mtime > OLD_NAMING_MIN_AGE_S:
                old.append((entry.name, entry.path))
                old_stat[entry.name] = st
            continue
        assert m is not None  # not of the old naming: of the new
        pid = int(m.group(1))
        if pid == os.getpid() or _pid_running(pid):
            continue
        if _unlink_checked(directory, entry.name, st):
            removed.append(entry.path)
    if old:
        held = _held_by_any_process(directory)
        real = os.path.realpath(directory)
        for name, path in old:
            if os.path.join(real, name) in held:
                continue
            if _unlink_checked(directory, name, old_stat[name]):
                removed.append(path)
    return removed


def _unlink_checked(directory: str, name: str, st: os.stat_result) -> bool:
    """Unlink ``name`` if it is still the file ``st`` describes (not swapped for a symlink or
    another file since it was looked at). ``unlink`` itself never follows a symlink."""
    try:
        dfd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        now = os.stat(name, dir_fd=dfd, follow_symlinks=False)
        if (now.st_ino, now.st_dev) != (st.st_ino, st.st_dev) or not stat.S_ISREG(now.st_mode):
            return False
        os.unlink(name, dir_fd=dfd)
        return True
    except OSError:
        return False
    finally:
        os.close(dfd)


class MappedArray:
    """A ``.npy`` file mapped with :class:`mmap.mmap` (``MAP_SHARED``), the whole file from
    offset 0: :attr:`array` is an ndarray view on the data after the header, :attr:`address`
    and :attr:`nbytes` the mapped region (page-aligned start). Read-only unless ``writable``.
    The file descriptor stays open until the release (a discard shortens the file through it).
    """

    def __init__(self, path: str, writable: bool = False):
        self.path = path
        self.unlinked = False
        self.closed = False
        flags = os.O_NOFOLLOW | os.O_CLOEXEC
        try:  # read-write even for a read-only mapping: a discard shortens the file through it
            fd = os.open(path, os.O_RDWR | flags)
            self._fd_writable = True
        except PermissionError:
            if writable:
                raise
            fd = os.open(path, os.O_RDONLY | flags)
            self._fd_writable = False
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                raise ValueError(f"{path}: not a regular file")
            with open(fd, "rb", closefd=False) as fh:
                version = npy_format.read_magic(fh)
                if version == (1, 0):
                    shape, fortran, dtype = npy_format.read_array_header_1_0(fh)
                elif version == (2, 0):
                    shape, fortran, dtype = npy_format.read_array_header_2_0(fh)
                else:
                    raise ValueError(f"{path}: .npy version {version} is not supported")
                offset = fh.tell()
            if dtype.hasobject:
                raise ValueError(f"{path}: an object array cannot be mapped")
            need = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if st.st_size < need:
                raise ValueError(f"{path}: {st.st_size} bytes, the header needs {need}")
            self._fd = fd
            self.file_bytes = st.st_size
            # ACCESS_READ / ACCESS_WRITE: MAP_SHARED, and the buffer (so the array) read-only or not
            self._mmap = mmap.mmap(fd, st.st_size,
                                   access=mmap.ACCESS_WRITE if writable else mmap.ACCESS_READ)
        except BaseException:
            os.close(fd)
            raise
        probe = np.frombuffer(self._mmap, dtype=np.uint8, count=1)
        self.address: int = probe.ctypes.data
        del probe
        self.nbytes: int = len(self._mmap)
        self.offset = offset
        # frombuffer keeps a memoryview of the mmap as the array's base, so the mmap refuses to
        # close while any view of it lives (np.ndarray(buffer=...) would not: a use after unmap)
        count = int(np.prod(shape, dtype=np.int64))
        flat = np.frombuffer(self._mmap, dtype=dtype, count=count, offset=offset)
        self.array: np.ndarray | None = flat.reshape(shape, order="F" if fortran else "C")

    @classmethod
    def create(cls, path: str, shape, dtype=np.float64) -> MappedArray:
        """Write a ``.npy`` header for ``shape``/``dtype`` into ``path`` (an existing empty file
        from :func:`new_path`, or a new one), size the file (sparse: nothing allocated) and map
        it read-write. Nothing is touched: a page is allocated (and locked, under mlockall) when
        first written."""
        dtype = np.dtype(dtype)
        shape = tuple(int(n) for n in shape)
        header = {"descr": npy_format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        try:
            with open(fd, "wb", closefd=False) as fh:
                fh.truncate(0)
                try:
                    npy_format.write_array_header_1_0(fh, header)
                except ValueError:  # a header over 64 KiB
                    npy_format.write_array_header_2_0(fh, header)
                offset = fh.tell()
            os.ftruncate(fd, offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize)
        finally:
            os.close(fd)
        return cls(path, writable=True)

    def unlink(self) -> None:
        """Remove the file's name; the mapping (and the open descriptor) stay valid."""
        if not self.unlinked:
            self.unlinked = True
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

    def _close_mapping(self) -> None:
        """Delete the array view and close the mmap (raises BufferError while a view lives)."""
        self.array = None
        self._mmap.close()
        self.closed = True

    def close(self) -> None:
        """Unmap and close at once (not for a cycle: see :class:`Releaser`)."""
        if not self.closed:
            self._close_mapping()
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self):  # dropped without a release: at least the descriptor goes
        fd = getattr(self, "_fd", -1)
        if fd >= 0:
            self._fd = -1
            os.close(fd)

    def __enter__(self) -> MappedArray:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_UNMAP, _CLOSE, _FREE = 0, 1, 2


class _Entry:
    __slots__ = ("mapped", "discard", "on_closed", "phase", "done", "size", "blocked")

    def __init__(self, mapped: MappedArray, discard: bool, on_closed):
        self.mapped = mapped
        self.discard = discard
        self.on_closed = on_closed
        self.phase = _UNMAP
        self.done = 0  # bytes of the mapping unlocked and advised
        self.size = mapped.file_bytes  # the file's size, shortened by the free pieces
        self.blocked = False  # its close was refused at the last try (a view is alive)


class Releaser:
    """Releases mappings a bounded piece at a time (see the module docstring). The caller
    :meth:`add` s a :class:`MappedArray` and drops every view it holds of it; the Releaser holds
    the MappedArray until it is closed (and, when discarded, its file freed and unlinked).
    Mappings are worked on in the order they were added."""

    def __init__(self, dontneed_locked: bool = True):
        self.dontneed_locked = dontneed_locked
        """Unmap pieces with one ``madvise(MADV_DONTNEED_LOCKED)`` (Linux 5.18+: zaps locked
        pages, ~40 % cheaper than munlock + DONTNEED); set false by the first refusal (an older
        kernel), then munlock + DONTNEED."""
        self._queue: deque[_Entry] = deque()
        self.pending_bytes = 0
        """Bytes of work left: unmap work (the mapping) plus free work (a discarded file)."""

    def __len__(self) -> int:
        return len(self._queue)

    @property
    def blocked(self) -> int:
        """Mappings whose close was refused at the last try: a view of them is still alive
        (each is retried when its turn comes again, one try per step)."""
        return sum(e.blocked for e in self._queue)

    def add(self, mapped: MappedArray, discard: bool = False, on_closed=None) -> None:
        """Queue ``mapped`` for release. ``discard``: nobody needs the file's contents any more
        (its pages are freed piece by piece after the mapping is closed, and it is unlinked);
        otherwise the file stays (unless :meth:`MappedArray.unlink` was called: then its last
        holder frees it, in one go). ``on_closed(mapped)`` is called by the step that finishes
        (mapping and descriptor closed, and a discarded file freed and unlinked): e.g. to hand
        the file to another process (a record to summarise, a plan for the planning process
        to unlink, so that it frees the pages). It runs inside :meth:`step`: keep it short."""
        if mapped.closed and (mapped._fd < 0 or not discard):
            mapped.close()
            if on_closed is not None:
                on_closed(mapped)
            return
        e = _Entry(mapped, discard, on_closed)
        if mapped.closed:
            e.phase, e.done = _FREE, mapped.nbytes
        self._queue.append(e)
        self.pending_bytes += (mapped.nbytes - e.done) + (e.size if discard else 0)

    def release_when_dropped(self, owner: object, mapped: MappedArray, discard: bool = False,
                             on_closed=None):
        """Queue ``mapped`` when ``owner`` (e.g. the LegTrajectory built on its array) is
        garbage: a ``weakref.finalize`` (it runs where the last reference goes, inside a cycle:
        an append, nothing more). Returns the finalizer (``.detach()`` cancels it)."""
        import weakref

        f = weakref.finalize(owner, self.add, mapped, discard, on_closed)
        f.atexit = False
        return f

    def step(self, max_bytes: int = DEFAULT_STEP_BYTES) -> bool:
        """One bounded piece of the oldest queued release: at most ``max_bytes`` (rounded down to
        whole pages, at least one) unlocked and advised, or the close of a fully advised mapping
        (or a try: refused while a view of it lives), or at most ``max_bytes //``
        :data:`FREE_DIVISOR` of a discarded file freed. Returns whether another step could do
        work now: False when the queue is empty or every queued mapping waits for its views to
        be dropped (``len(releaser)`` still counts those; keep stepping while it is not 0, a
        retry is cheap)."""
        q = self._queue
        if not q:
            return False
        e = q[0]
        m = e.mapped
        chunk = max(max_bytes - max_bytes % PAGE, PAGE)
        if e.phase == _UNMAP:
            start = e.done
            n = min(chunk, m.nbytes - start)
            # advise from the start of the 2 MiB block this chunk starts in (already empty: a
            # walk of at most 512 entries), so that a call covers each block whole: the kernel
            # (PT_RECLAIM, 6.14+) then frees its page table, and the close has none to free
            block = max((m.address + start) // _PMD * _PMD - m.address, 0)
            if self.dontneed_locked:
                try:
                    m._mmap.madvise(_MADV_DONTNEED_LOCKED, block, start + n - block)
                except OSError:  # EINVAL before Linux 5.18: munlock, then DONTNEED
                    self.dontneed_locked = False
            if not self.dontneed_locked:
                _munlock(m.address + start, n)  # ENOMEM / EINVAL (nothing locked there): fine
                try:
                    m._mmap.madvise(_MADV_DONTNEED, block, start + n - block)
                except OSError:  # still locked (munlock refused): the close will do it all
                    pass
            e.done = start + n
            self.pending_bytes -= n
            if e.done >= m.nbytes:
                e.phase = _CLOSE
            return True
        if e.phase == _CLOSE:
            try:
                m._close_mapping()
            except BufferError:  # a view is still alive: keep it mapped, try again later
                e.blocked = True
                q.rotate(-1)
                return not all(x.blocked for x in q)
            e.blocked = False
            if not e.discard:
                self._finish(q, e)
                return bool(q)
            e.phase = _FREE
            return True
        # _FREE: shorten the file from its end
        n = min(max(chunk // FREE_DIVISOR // PAGE * PAGE, PAGE), e.size)
        if m._fd_writable:
            try:
                os.ftruncate(m._fd, e.size - n)
            except OSError:  # cannot shorten it: the unlink and close free it all at once
                n = e.size
        else:
            n = e.size
        e.size -= n
        self.pending_bytes -= n
        if e.size == 0:
            self._finish(q, e)
        return bool(q)

    def _finish(self, q: deque, e: _Entry) -> None:
        m = e.mapped
        q.popleft()
        if e.discard:
            e.mapped.unlink()
        os.close(m._fd)
        m._fd = -1
        if e.on_closed is not None:
            e.on_closed(m)

    def close(self) -> None:
        """Release everything at once (shutdown). A mapping with a live view is left to the
        process's exit; a discarded file is unlinked either way."""
        while self._queue:
            e = self._queue.popleft()
            m = e.mapped
            try:
                if not m.closed:
                    m._close_mapping()
            except BufferError:
                pass
            if e.discard:
                m.unlink()
            if m._fd >= 0:
                os.close(m._fd)
                m._fd = -1
        self.pending_bytes = 0
