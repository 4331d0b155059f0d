#!/usr/bin/env python3
"""What releasing a large shared-memory mapping costs in a process under mlockall, at once and
spread over bounded steps (``stewartd.runtime.shm.Releaser``).

Usage: .venv/bin/python tools/bench_release.py [--chunks MIB,...] [--repeat N] [--fifo PRIO]
                                               [--seconds S] [--json OUT]

The process locks its memory as the daemon does (``mlockall(MCL_CURRENT)`` then
``MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT``; refused is reported and the figures are then those
of an unlocked process). Two files in ``stewartd.runtime.shm.shm_dir()`` the size of a ``--seconds``
(default 600) run at 1 kHz: a plan (``(n, 37)`` float64, 178 MB for 600 s, written with
``np.save`` as the planning process writes it, mapped read-only and unlinked at once as the loop
does) and a run record (``(n, 13)`` float64, 62 MB, created sparse and mapped read-write as the
daemon does; kept, as the planner reads it). Every page is touched (a read per page of the
plan, a write per page of the record), so every page is locked, as after a whole run.

Cases, each ``--repeat`` times (default 3), the garbage collector disabled around each:

* ``numpy memmap + del`` (today's code): ``np.load(mmap_mode='r')`` (plan; unlinked after
  mapping) or ``open_memmap(mode='w+')`` (record; ``flush()`` then ``del``, the flush timed
  apart): the time of the ``del`` that drops the last view (munmap, and for the unlinked plan
  the freeing of its pages).
* ``at once``: :meth:`MappedArray.close` (views dropped, mmap closed, descriptor closed).
* ``plan 2 % touched``: the same for a plan of which only the first 2 % of the pages were read
  (a stop 12 s into a 600 s run).
* ``Releaser, C MiB``: ``add`` (the plan with ``discard=True``, the record without) and
  ``step(C MiB)`` until done, one step a millisecond (an absolute sleep in between, as the
  loop does): per step p50 / p99 / max (over all repeats), the steps of one release, and
  p50 / p99 / max of each kind of step (unmap = MADV_DONTNEED_LOCKED of C, or munlock +
  MADV_DONTNEED of C: both methods are measured; close; free = ftruncate by C /
  ``shm.FREE_DIVISOR``), with the steps over 1 ms and the machine's CPU steal time
  (/proc/stat) over the repeats: a step over 1 ms with steal is the hypervisor's.
* ``breakdown``: at 1 MiB, one a millisecond, munlock, MADV_DONTNEED, munmap of the advised
  mapping and ftruncate timed apart, and MADV_DONTNEED_LOCKED on another mapping (per MiB:
  median and max).
* ``unlocked``: after ``munlockall()``, today's path again (what munmap costs when nothing is
  locked).

Figures: microseconds from ``time.perf_counter_ns`` around the one call. The machine may be a
shared VM: the maxima include its stalls; ``--fifo PRIO`` runs the measurement at SCHED_FIFO
(as the loop runs) so that other tasks do not preempt it. Each timed call comes after a 100 ms
sleep: at SCHED_FIFO, a process that ran 950 ms of the last second (writing and touching the
files) is throttled for 50 ms (``kernel.sched_rt_runtime_us``), which would be timed too.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import mmap
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from stewartd.runtime import shm  # noqa: E402

MIB = 1 << 20
PERIOD_NS = 1_000_000
PLAN_COLS, RECORD_COLS = 37, 13


def lock_memory() -> str:
    libc = shm._libc
    MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
    if (libc.mlockall(MCL_CURRENT) == 0
            and libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0):
        return "current|future|onfault"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        return "current|future"
    return f"refused ({os.strerror(ctypes.get_errno())})"


def vm_locked_kib() -> int:
    for line in open("/proc/self/status"):
        if line.startswith("VmLck:"):
            return int(line.split()[1])
    return -1


def write_plan(rows: int) -> str:
    path = shm.new_path("plan")
    table = np.empty((rows, PLAN_COLS))
    table[:] = np.arange(PLAN_COLS, dtype=np.float64)
    with open(path, "wb") as fh:
        np.save(fh, table)
    del table
    return path


def touch(array: np.ndarray, fraction: float = 1.0, write: bool = False) -> None:
    flat = array.reshape(-1)
    step = mmap.PAGESIZE // array.itemsize
    stop = int(len(flat) * fraction)
    if write:
        flat[:stop:step] = 1.0
    else:
        float(flat[:stop:step].sum())


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def sleep_until_ns(deadline_ns: int) -> None:
    """Absolute sleep on CLOCK_MONOTONIC, as the daemon's loop sleeps."""
    ts = _Timespec(deadline_ns // 1_000_000_000, deadline_ns % 1_000_000_000)
    while shm._libc.clock_nanosleep(1, 1, ctypes.byref(ts), None) == 4:  # EINTR
        pass


def settle() -> None:
    """Sleep a while before a timed call: a process at SCHED_FIFO that has run for 950 ms of
    the last second is throttled (sched_rt_runtime_us), which would show as a 50 ms call."""
    time.sleep(0.1)


def timed(fn) -> int:
    settle()
    gc.disable()
    try:
        t0 = time.perf_counter_ns()
        fn()
        return time.perf_counter_ns() - t0
    finally:
        gc.enable()


def case_numpy_plan(rows: int, fraction: float = 1.0) -> dict:
    path = write_plan(rows)
    table = np.load(path, mmap_mode="r")
    os.unlink(path)
    touch(table, fraction)
    cols = [table[:, 0]] + [table[:, 1 + 6 * j:7 + 6 * j] for j in range(6)]  # a LegTrajectory
    box = [cols]
    del table, cols
    return {"drop": timed(lambda: box.clear())}


def case_numpy_record(rows: int) -> dict:
    path = shm.new_path("run")
    table = np.lib.format.open_memmap(path, mode="w+", dtype=np.float64, shape=(rows, RECORD_COLS))
    touch(table, write=True)
    flush = timed(table.flush)
    box = [table]
    del table
    drop = timed(lambda: box.clear())
    os.unlink(path)  # (the planner's job; not timed)
    return {"flush": flush, "drop": drop}


def mapped_plan(rows: int, fraction: float = 1.0) -> shm.MappedArray:
    m = shm.MappedArray(write_plan(rows))
    m.unlink()
    touch(m.array, fraction)
    return m


def mapped_record(rows: int) -> shm.MappedArray:
    m = shm.MappedArray.create(shm.new_path("run"), (rows, RECORD_COLS))
    touch(m.array, write=True)
    return m


def case_at_once(m: shm.MappedArray) -> dict:
    path, keep = m.path, not m.unlinked
    t = timed(m.close)
    if keep:
        os.unlink(path)
    return {"drop": t}


def case_releaser(m: shm.MappedArray, chunk: int, discard: bool, locked: bool) -> dict:
    path, keep = m.path, not discard
    r = shm.Releaser(dontneed_locked=locked)
    r.add(m, discard=discard)
    del m
    steps: list[tuple[int, int]] = []
    pending = r.pending_bytes
    settle()
    gc.disable()
    try:
        more = True
        next_ns = time.monotonic_ns()
        while more or len(r):  # one step a 1 ms period, sleeping in between, as in the loop
            next_ns += PERIOD_NS
            sleep_until_ns(next_ns)
            kind = r._queue[0].phase if r._queue else 0
            t0 = time.perf_counter_ns()
            more = r.step(chunk)
            steps.append((kind, time.perf_counter_ns() - t0))
            assert pending - r.pending_bytes <= chunk
            pending = r.pending_bytes
    finally:
        gc.enable()
    if keep:
        os.unlink(path)
    return {"steps": steps, "locked": r.dontneed_locked}


def case_breakdown(rows: int, chunk: int) -> dict:
    m = mapped_plan(rows)
    out = {"munlock": [], "dontneed": [], "dontneed_locked": [], "munmap": [], "ftruncate": []}
    settle()
    gc.disable()
    try:
        next_ns = time.monotonic_ns()
        for start in range(0, m.nbytes, chunk):
            next_ns += PERIOD_NS
            sleep_until_ns(next_ns)
            n = min(chunk, m.nbytes - start)
            t0 = time.perf_counter_ns()
            shm._munlock(m.address + start, n)
            t1 = time.perf_counter_ns()
            m._mmap.madvise(mmap.MADV_DONTNEED, start, n)
            t2 = time.perf_counter_ns()
            out["munlock"].append((t1 - t0) / 1e3 * MIB / n)
            out["dontneed"].append((t2 - t1) / 1e3 * MIB / n)
        t0 = time.perf_counter_ns()
        m._close_mapping()
        out["munmap"].append((time.perf_counter_ns() - t0) / 1e3)
        size = m.file_bytes
        while size:
            next_ns += PERIOD_NS
            sleep_until_ns(next_ns)
            n = min(chunk, size)
            t0 = time.perf_counter_ns()
            os.ftruncate(m._fd, size - n)
            out["ftruncate"].append((time.perf_counter_ns() - t0) / 1e3 * MIB / n)
            size -= n
    finally:
        gc.enable()
    m.close()
    m = mapped_plan(rows)
    settle()
    gc.disable()
    try:
        next_ns = time.monotonic_ns()
        for start in range(0, m.nbytes, chunk):
            next_ns += PERIOD_NS
            sleep_until_ns(next_ns)
            n = min(chunk, m.nbytes - start)
            t0 = time.perf_counter_ns()
            m._mmap.madvise(shm._MADV_DONTNEED_LOCKED, start, n)
            out["dontneed_locked"].append((time.perf_counter_ns() - t0) / 1e3 * MIB / n)
    except OSError:  # before Linux 5.18
        out["dontneed_locked"] = [float("nan")]
    finally:
        gc.enable()
    m.close()
    return out


def steal_ms() -> float:
    """The machine's CPU steal time so far (/proc/stat, all CPUs)."""
    with open("/proc/stat") as fh:
        fields = fh.readline().split()
    return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")


def pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--chunks", default="0.0625,0.125,0.25,0.5,1,2,4,8",
                    help="Releaser chunk sizes, MiB")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=600.0, help="run length at 1 kHz")
    ap.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="measure at SCHED_FIFO")
    ap.add_argument("--json", default=None, metavar="OUT")
    args = ap.parse_args(argv)
    chunks = [int(float(c) * MIB) for c in args.chunks.split(",")]
    rows = int(round(args.seconds * 1000)) + 1

    removed = shm.remove_stale()
    lock = lock_memory()
    sched = "SCHED_OTHER"
    if args.fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            sched = f"SCHED_FIFO {args.fifo}"
        except OSError as err:
            sched = f"SCHED_OTHER (FIFO refused: {err.strerror})"
    print(f"# release of shared-memory mappings: {os.uname().release}, {os.cpu_count()} CPUs, "
          f"mlockall {lock}, {sched}, dir {shm.shm_dir()}, "
          f"plan {rows * PLAN_COLS * 8 / 1e6:.0f} MB, "
          f"record {rows * RECORD_COLS * 8 / 1e6:.0f} MB, "
          f"repeat {args.repeat}" + (f", removed stale {removed}" if removed else ""))
    before = vm_locked_kib()
    probe = mapped_plan(rows)
    print(f"# VmLck: {before / 1024:.0f} MiB, with a touched plan mapped "
          f"{vm_locked_kib() / 1024:.0f} MiB")
    probe.close()

    rows_out = []  # (case, mapping, chunk, steps, p50, p99, max, total_ms, slowest by kind)

    def once(case, mapping, values_ns):
        us = [v / 1e3 for v in values_ns]
        rows_out.append((case, mapping, "-", 1, pct(us, 50), pct(us, 99), max(us),
                         pct(us, 50) / 1e3, ""))

    for name, make_numpy, make_mapped, discard in (
            ("plan", lambda: case_numpy_plan(rows), lambda: mapped_plan(rows), True),
            ("record", lambda: case_numpy_record(rows), lambda: mapped_record(rows), False)):
        got = [make_numpy() for _ in range(args.repeat)]
        once("numpy memmap + del (today)", name, [g["drop"] for g in got])
        if name == "record":
            once("numpy memmap flush (today)", name, [g["flush"] for g in got])
        if name == "plan":
            once("numpy memmap + del, 2 % touched", name,
                 [case_numpy_plan(rows, 0.02)["drop"] for _ in range(args.repeat)])
        once("at once (MappedArray.close)", name,
             [case_at_once(make_mapped())["drop"] for _ in range(args.repeat)])
        for locked, chunk in [(True, c) for c in chunks] + [(False, c) for c in chunks]:
            s0 = steal_ms()
            got = [case_releaser(make_mapped(), chunk, discard, locked)
                   for _ in range(args.repeat)]
            runs = [g["steps"] for g in got]
            method = "DONTNEED_LOCKED" if got[0]["locked"] else "munlock + DONTNEED"
            stolen = steal_ms() - s0
            us = [t / 1e3 for run in runs for _, t in run]
            by_kind: dict[str, list[float]] = {}
            for run in runs:
                for kind, t in run:
                    by_kind.setdefault(("unmap", "close", "free")[kind], []).append(t / 1e3)
            kinds = " / ".join(f"{k} {pct(v, 50):.0f}, {pct(v, 99):.0f}, {max(v):.0f}"
                               for k, v in by_kind.items())
            over = sum(t > 1e6 for run in runs for _, t in run)
            kinds += f" ({over} steps > 1 ms; steal {stolen:.0f} ms)"
            rows_out.append((f"Releaser {method}, {chunk / MIB:g} MiB", name, f"{chunk / MIB:g}",
                             len(runs[0]),
                             pct(us, 50), pct(us, 99), max(us), sum(us) / len(runs) / 1e3, kinds))

    breakdown = [case_breakdown(rows, MIB) for _ in range(args.repeat)]
    joined = {k: [v for b in breakdown for v in b[k]] for k in breakdown[0]}

    shm._libc.munlockall()
    unlocked_plan = [case_numpy_plan(rows)["drop"] for _ in range(args.repeat)]
    unlocked_record = [case_numpy_record(rows)["drop"] for _ in range(args.repeat)]
    unlocked_at_once = [case_at_once(mapped_record(rows))["drop"] for _ in range(args.repeat)]
    once("unlocked: numpy memmap + del", "plan", unlocked_plan)
    once("unlocked: numpy memmap + del", "record", unlocked_record)
    once("unlocked: at once (record, file kept)", "record", unlocked_at_once)

    print()
    print("| case | mapping | steps | p50 us | p99 us | max us | total ms "
          "| by kind: p50, p99, max us |")
    print("|---|---|---:|---:|---:|---:|---:|---|")
    for case, mapping, _chunk, steps, p50, p99, mx, total, kinds in rows_out:
        print(f"| {case} | {mapping} | {steps} | {p50:.0f} | {p99:.0f} | {mx:.0f} | {total:.1f} "
              f"| {kinds} |")
    print()
    print("Per-step cost (for the Releaser rows) and per-call cost (the rest); total ms: the")
    print("median single call, or the sum of one release's steps.")
    print()
    print("| breakdown at 1 MiB chunks (plan) | median us per MiB | max us per MiB |")
    print("|---|---:|---:|")
    for k in ("munlock", "dontneed", "dontneed_locked", "ftruncate"):
        print(f"| {k} | {pct(joined[k], 50):.0f} | {max(joined[k]):.0f} |")
    print(f"| munmap of the advised mapping (whole, us) | {pct(joined['munmap'], 50):.0f} | "
          f"{max(joined['munmap']):.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"mlockall": lock, "sched": sched, "rows": rows_out,
                                               "breakdown": joined}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
