#!/usr/bin/env python3
"""Realtime benchmark of the daemon against cyclictest, on this machine.

Usage: .venv/bin/python tools/bench_realtime.py [--duration S] [--config FILE]
                                                [--no-flood | --flood-only] [--priority P]
                                                [--cpu N] [--profile NAME] [--json [OUT]]
                                                [--keep-temp]

Each run starts ``stewartd --backend sil --clock realtime`` on the rig file, waits for STANDBY
and then opens a measurement window of ``--duration`` seconds (default 60): cyclictest
(rt-tests) starts at the same moment, for the same duration, at the same SCHED_FIFO priority
and the same period as the daemon's loop, and the daemon's loop statistics are reset
(``stats`` with ``reset``; a daemon without that command is measured from its start). In the
window the platform engages (about 20 s on the motion bed) and then runs the built-in profile
(default ``paper-angular``, about 34 s), again while more than 5 s are left, so that the window
is mostly motion. At the end of the window the daemon's statistics are read, and the daemon is
stopped with ``estop`` then SIGTERM (killed after a timeout).

Runs: ``no flood``, then ``flood`` (``--no-flood`` / ``--flood-only`` pick one). In the flood
run, two client processes at normal priority work the daemon's socket for the whole window:
one pipelines ``status`` requests as fast as the socket takes them (reading the replies as
they come, reconnecting when dropped), the other connects every 20 ms and sends something
wrong (an oversized frame, bytes that are not msgpack, a frame that is not a map, bad
envelopes, random bytes, a truncated frame), reads the refusal and reconnects.

Figures: the daemon's cycles; missed deadlines (the periods a cycle overran into, as a
percentage of the scheduled periods, cycles + missed); lateness (the wake-up time of a cycle
after its absolute deadline, what cyclictest calls latency) and compute (``ControlLoop.cycle``)
p50/p99/max; cyclictest's p50/p99/max from its histogram (1 us bins, ``-h``; samples beyond the
histogram are "overflows", counted above its top); the ratio of the daemon's lateness p99 to
cyclictest's. The daemon's percentiles are the upper edges of its log-spaced bins (about 6 %
wide), cyclictest's are its 1 us bins (nearest rank). Where the missed deadlines came is
located between the bench's status polls (every 0.25 s) and set against cyclictest's wake-ups a
period or more late (``--spike``) in the same interval: a miss while cyclictest was late too is
the machine's (a shared VM's stalls); one while it was on time is the daemon's own, or a stall
of a CPU cyclictest was not on (pin both with ``--cpu`` to tell). The machine's CPU steal time
over the window (/proc/stat) is shown too.

Targets: ratio <= 2, compute p99 <= 250 us, missed deadlines < 0.1 % (or no more than
cyclictest's missed periods, what a loop that does no work misses here). Exit status 0 when
every target passes, 1 when one fails, 2 when the benchmark could not run.

``--cpu N`` pins the daemon's loop and cyclictest to the same CPU, so that a stall of that CPU
(a shared VM's vCPU descheduled) reaches both; unpinned, each may be on another CPU and see its
own stalls. cyclictest then runs one priority above the daemon (at the same priority it would
wait behind every cycle it woke during).

Needs root (SCHED_FIFO, mlockall) and cyclictest (``apt-get install rt-tests``). Everything
(socket, logs, a copy of the rig file when ``--priority`` or ``--cpu`` differ from its
``[loop]``) lives in a temporary directory, removed at the end unless ``--keep-temp``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import deque
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

TARGET_RATIO = 2.0
TARGET_COMPUTE_P99_US = 250.0
TARGET_MISSED_PCT = 0.1
RERUN_MARGIN_S = 5.0  # start (another) profile run only while more than this is left
POLL_S = 0.25  # how often the bench looks at the daemon's state in the window
PLAN_TIMEOUT_S = 30.0  # engage and run answer once their plan is made (off the loop's thread)


class BenchError(RuntimeError):
    """The benchmark cannot run (or a run could not be measured); the message says why."""


# ---------------------------------------------------------------------------------------------
# cyclictest's histogram


@dataclass
class CyclictestHistogram:
    """What ``cyclictest -h US`` prints: per-microsecond counts (summed over the threads), the
    samples above the histogram's top (overflows) and the summary lines."""

    counts: list[int]
    overflows: int = 0
    min_us: int | None = None
    avg_us: float | None = None
    max_us: int | None = None

    @property
    def samples(self) -> int:
        return sum(self.counts) + self.overflows

    def percentile(self, q: float) -> float:
        return histogram_percentile(self.counts, q, self.overflows)

    def at_least(self, threshold_us: int) -> int:
        """Samples of ``threshold_us`` or more (the overflows are all counted: keep the
        threshold within the histogram)."""
        return sum(self.counts[max(threshold_us, 0):]) + self.overflows

    def missed_periods(self, period_us: int) -> int:
        """The deadlines cyclictest skipped: a wake-up ``L`` late skips the ``floor(L / P)``
        deadlines that passed meanwhile (its ``while (now > next) next += interval``), the
        daemon's count of missed deadlines for a loop that does no work. An overflow counts
        as the histogram's top, the largest one as the reported maximum."""
        n = sum(c * (v // period_us) for v, c in enumerate(self.counts) if v >= period_us)
        if self.overflows:
            top = len(self.counts)
            n += (self.overflows - 1) * (top // period_us)
            n += (self.max_us if self.max_us is not None else top) // period_us
        return n

    def maximum(self) -> float:
        """The largest latency: cyclictest's ``Max Latencies`` (exact, overflows included),
        else the highest non-empty bin."""
        if self.max_us is not None:
            return float(self.max_us)
        if self.overflows:
            return math.inf
        top = max((i for i, c in enumerate(self.counts) if c), default=None)
        return math.nan if top is None else float(top)


def histogram_percentile(counts: list[int], q: float, overflows: int = 0) -> float:
    """Nearest-rank percentile ``q`` (0-100) of a histogram whose bin ``i`` holds the samples of
    value ``i`` (cyclictest: whole microseconds). ``overflows`` are samples above the last bin:
    a rank among them gives ``inf``. No samples gives ``nan``."""
    if not 0 <= q <= 100:
        raise ValueError(f"percentile {q} is not within 0..100")
    n = sum(counts) + overflows
    if n == 0:
        return math.nan
    rank = max(1, math.ceil(round(q * n / 100.0, 9)))  # round: 99.9 % of 1000 is 999, not 999.0000001
    cum = 0
    for value, c in enumerate(counts):
        cum += c
        if cum >= rank:
            return float(value)
    return math.inf


_SUMMARY = re.compile(r"^#\s*(Total|Min Latencies|Avg Latencies|Max Latencies|Histogram Overflows)"
                      r"\s*:\s*(.*)$")


def parse_cyclictest_histogram(text: str) -> CyclictestHistogram:
    """Parse cyclictest's ``-h`` output: ``NNNNNN CCCCCC [CCCCCC ...]`` lines (value in us, then
    one count per thread), then ``# Total:``, ``# Min/Avg/Max Latencies:`` and
    ``# Histogram Overflows:`` (one value per thread; counts are summed, min/max taken over the
    threads). Raises :class:`BenchError` when there is no histogram in ``text``."""
    counts: dict[int, int] = {}
    seen_header = False
    summary: dict[str, list[float]] = {}
    for raw in text.splitlines():
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            if line.lstrip("# ").startswith("Histogram") and ":" not in line:
                seen_header = True
                continue
            m = _SUMMARY.match(line)
            if m:
                values = []
                for tok in m.group(2).split():
                    try:
                        values.append(float(tok))
                    except ValueError:
                        break
                summary[m.group(1)] = values
            continue
        parts = line.split()
        if len(parts) < 2 or not all(p.isdigit() for p in parts):
            continue
        value = int(parts[0])
        counts[value] = counts.get(value, 0) + sum(int(p) for p in parts[1:])
    if not counts and not seen_header:
        raise BenchError("no histogram in cyclictest's output")
    size = max(counts) + 1 if counts else 0
    dense = [0] * size
    for value, c in counts.items():
        dense[value] = c

    def one(key: str, how) -> float | None:
        vals = summary.get(key)
        return how(vals) if vals else None

    mn = one("Min Latencies", min)
    mx = one("Max Latencies", max)
    avg = one("Avg Latencies", lambda v: sum(v) / len(v))
    return CyclictestHistogram(counts=dense,
                               overflows=int(sum(summary.get("Histogram Overflows", []) or [0])),
                               min_us=None if mn is None else int(mn), avg_us=avg,
                               max_us=None if mx is None else int(mx))


_SPIKE = re.compile(r"^T:\s*(\d+)\s+Spike:\s*(\d+):\s*TS:\s*(\d+)")


def parse_cyclictest_spikes(text: str) -> list[tuple[float, int]]:
    """cyclictest's ``--spike=US`` lines (``T: 0 Spike:  2772: TS:   1362155585``): the
    wake-ups over the trigger as (CLOCK_MONOTONIC seconds, latency in us)."""
    out = []
    for line in text.splitlines():
        m = _SPIKE.match(line.strip())
        if m:
            out.append((int(m.group(3)) / 1e6, int(m.group(2))))
    return out


def correlate_misses(misses: list[dict], spikes: list[tuple[float, int]], t0: float,
                     slop_s: float = 0.05) -> dict:
    """Mark each interval of ``misses`` (window seconds ``from_s``..``to_s``) with the
    cyclictest wake-ups a period or more late that fell in it (``spikes``: monotonic seconds,
    us; ``t0``: the window's start): a miss the machine's own noise explains, and one it does
    not."""
    shared = alone = 0
    for m in misses:
        lo, hi = m["from_s"] - slop_s, m["to_s"] + slop_s
        m["cyclictest_late_us"] = [lat for ts, lat in spikes if lo <= ts - t0 <= hi]
        if m["cyclictest_late_us"]:
            shared += m["missed"]
        else:
            alone += m["missed"]
    return {"missed_with_cyclictest_late": shared, "missed_alone": alone,
            "intervals": len(misses),
            "intervals_with_cyclictest_late": sum(1 for m in misses if m["cyclictest_late_us"])}


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat (None when unreadable)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    values = [int(v) for v in fields[1:]]
    steal = values[7] if len(values) > 7 else 0
    return steal, sum(values[:8])


# ---------------------------------------------------------------------------------------------
# Figures, verdicts and the table


def _us(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e6


def daemon_figures(stats: dict) -> dict:
    """The daemon's loop statistics (``stats`` / ``status.loop``, seconds) in microseconds, with
    the missed deadlines as a percentage of the scheduled periods."""
    cycles = int(stats["cycles"])
    missed = int(stats["missed_deadlines"])
    periods = cycles + missed
    out = {"cycles": cycles, "missed_deadlines": missed,
           "missed_pct": 100.0 * missed / periods if periods else 0.0,
           "longest_overrun_streak": int(stats.get("longest_overrun_streak", 0))}
    for what in ("lateness", "compute"):
        for p in ("p50", "p99", "max"):
            out[f"{what}_{p}_us"] = _us(stats.get(f"{what}_{p}_s"))
    return out


def cyclictest_figures(hist: CyclictestHistogram, period_us: int) -> dict:
    return {"samples": hist.samples, "p50_us": hist.percentile(50), "p99_us": hist.percentile(99),
            "max_us": hist.maximum(), "avg_us": hist.avg_us, "overflows": hist.overflows,
            "histogram_us": len(hist.counts), "late_by_a_period": hist.at_least(period_us),
            "missed_periods": hist.missed_periods(period_us)}


def verdicts(d: dict, ct: dict | None) -> dict:
    """PASS/FAIL of the three targets for the daemon's figures ``d`` and cyclictest's ``ct``."""
    out = {}
    ratio = None
    if ct is not None:
        p99 = ct["p99_us"]
        if p99 and math.isfinite(p99) and d["lateness_p99_us"] is not None:
            ratio = d["lateness_p99_us"] / p99
    out["ratio"] = ratio
    out["ratio_ok"] = None if ratio is None else ratio <= TARGET_RATIO
    c99 = d["compute_p99_us"]
    out["compute_ok"] = None if c99 is None else c99 <= TARGET_COMPUTE_P99_US
    missed_ok = d["missed_pct"] < TARGET_MISSED_PCT
    out["missed_by"] = "pct" if missed_ok else None
    if not missed_ok and ct is not None and d["missed_deadlines"] <= ct["missed_periods"]:
        missed_ok, out["missed_by"] = True, "cyclictest"
    out["missed_ok"] = missed_ok
    out["all_ok"] = all(out[k] is True for k in ("ratio_ok", "compute_ok", "missed_ok"))
    return out


def _n(x: float | None, digits: int = 0) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "overflow"
    return f"{x:.{digits}f}"


def _triple(a, b, c) -> str:
    return f"{_n(a)} / {_n(b)} / {_n(c)}"


def _verdict(ok: bool | None) -> str:
    return "n/a" if ok is None else ("PASS" if ok else "FAIL")


def format_table(results: dict) -> str:
    """The runs side by side: one row per figure, one column per run, targets with PASS/FAIL."""
    runs = results["runs"]
    rows: list[tuple[str, str, list[str]]] = []

    def row(label: str, target: str, cells: list[str]) -> None:
        rows.append((label, target, cells))

    def cell(run, fn):
        try:
            return fn(run)
        except (KeyError, TypeError):
            return "n/a"

    row("daemon cycles", "", [cell(r, lambda r: str(r["daemon"]["cycles"])) for r in runs])
    row("missed deadlines", f"< {TARGET_MISSED_PCT:g} %",
        [cell(r, lambda r: f"{r['daemon']['missed_deadlines']} ({r['daemon']['missed_pct']:.3f} %) "
                           f"{_verdict(r['verdicts']['missed_ok'])}"
                           + (" (<= cyclictest)" if r["verdicts"].get("missed_by") == "cyclictest" else ""))
         for r in runs])
    row("longest overrun streak", "", [cell(r, lambda r: str(r["daemon"]["longest_overrun_streak"]))
                                       for r in runs])
    row("lateness p50/p99/max (us)", "",
        [cell(r, lambda r: _triple(r["daemon"]["lateness_p50_us"], r["daemon"]["lateness_p99_us"],
                                   r["daemon"]["lateness_max_us"])) for r in runs])
    row("compute p50/p99/max (us)", f"p99 <= {TARGET_COMPUTE_P99_US:g}",
        [cell(r, lambda r: _triple(r["daemon"]["compute_p50_us"], r["daemon"]["compute_p99_us"],
                                   r["daemon"]["compute_max_us"])
              + f" {_verdict(r['verdicts']['compute_ok'])}") for r in runs])
    row("cyclictest p50/p99/max (us)", "",
        [cell(r, lambda r: _triple(r["cyclictest"]["p50_us"], r["cyclictest"]["p99_us"],
                                   r["cyclictest"]["max_us"])) for r in runs])
    row("cyclictest missed periods", "",
        [cell(r, lambda r: f"{r['cyclictest']['missed_periods']} "
                           f"(in {r['cyclictest']['late_by_a_period']} late wake-ups)")
         for r in runs])
    row("missed while cyclictest late", "",
        [cell(r, lambda r: f"{r['miss_correlation']['missed_with_cyclictest_late']} of "
                           f"{r['daemon']['missed_deadlines']}") for r in runs])
    row("ratio lateness p99 / ct p99", f"<= {TARGET_RATIO:g}",
        [cell(r, lambda r: f"{_n(r['verdicts']['ratio'], 2)} {_verdict(r['verdicts']['ratio_ok'])}")
         for r in runs])
    row("faults", "", [cell(r, lambda r: ", ".join(f["code"] for f in r["daemon"]["faults"]) or "none")
                       for r in runs])
    row("motion in the window", "", [cell(r, lambda r: r["motion"]) for r in runs])
    row("CPU steal in the window", "", [cell(r, lambda r: f"{r['steal_pct']:.2f} %") for r in runs])
    if any(r.get("flood") for r in runs):
        row("flood: status answered", "",
            [cell(r, lambda r: (f"{r['flood']['status']['answered']} "
                                f"({r['flood']['status']['answered'] / r['flood']['status']['elapsed_s']:.0f}/s)")
                  if r.get("flood") else "-") for r in runs])
        row("flood: garbage connections", "",
            [cell(r, lambda r: (f"{r['flood']['garbage']['attempts']}, "
                                f"{sum(r['flood']['garbage']['refused'].values())} refusals, "
                                f"{r['flood']['garbage']['no_reply']} unanswered")
                  if r.get("flood") else "-") for r in runs])
    row("all targets", "", [cell(r, lambda r: _verdict(r["verdicts"]["all_ok"])) for r in runs])

    names = [r["name"] for r in runs]
    w0 = max(len("figure"), *(len(r[0]) for r in rows))
    w1 = max(len("target"), *(len(r[1]) for r in rows))
    wc = [max(len(names[i]), *(len(r[2][i]) for r in rows)) for i in range(len(runs))]
    lines = []
    head = f"{'figure':<{w0}}  {'target':<{w1}}  " + "  ".join(f"{n:<{w}}" for n, w in zip(names, wc))
    lines.append(head.rstrip())
    lines.append("-" * len(head.rstrip()))
    for label, target, cells in rows:
        lines.append((f"{label:<{w0}}  {target:<{w1}}  "
                      + "  ".join(f"{c:<{w}}" for c, w in zip(cells, wc))).rstrip())
    meta = results.get("meta", {})
    if meta:
        pinned = (f", both on CPU {meta['cpu']} (cyclictest at {meta.get('cyclictest_priority')})"
                  if meta.get("cpu") is not None else "")
        lines.insert(0, f"{meta.get('config', '?')}: {meta.get('period_us', '?')} us period, "
                        f"SCHED_FIFO {meta.get('priority', '?')}{pinned}, "
                        f"{meta.get('duration_s', '?')} s per run, {meta.get('cpus', '?')} CPUs, "
                        f"kernel {meta.get('kernel', '?')}")
        lines.insert(1, "")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Child processes


def _say(msg: str) -> None:
    print(f"bench_realtime: {msg}", file=sys.stderr, flush=True)


class Children:
    """The child processes of a run, each in its own process group, so that everything a child
    started (the daemon's planner) goes with it."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(argv, start_new_session=True, **kw)
        self.procs.append(p)
        return p

    @staticmethod
    def stop(p: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 5.0) -> float | None:
        """Signal the process group, wait, SIGKILL it after ``timeout_s``; returns the seconds
        the process took to exit, ``None`` when it had to be killed."""
        if p.poll() is not None:
            return 0.0
        t0 = time.monotonic()
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            return 0.0
        try:
            p.wait(timeout_s)
            return time.monotonic() - t0
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        return None

    def cleanup(self) -> None:
        for p in reversed(self.procs):
            self.stop(p, timeout_s=3.0)
            # a group whose leader is gone may still hold children (the daemon's planner)
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


def _tail(path: Path, lines: int = 25) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no output)"
    return "\n".join(text.splitlines()[-lines:]) or "(empty)"


def _log_events(path: Path) -> list[dict]:
    events = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return events
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return events


def rig_copy(config: Path, tmp: Path, loop: dict[str, int]) -> Path:
    """The rig file itself when its ``[loop]`` table already has the values of ``loop``
    (``rt_priority``, ``cpu``), else a copy in ``tmp`` with them (the daemon takes its priority
    and CPU from the rig file). The copy is the file's text with those lines replaced (or
    added at the end of ``[loop]``), checked by parsing it back."""
    have = tomllib.loads(config.read_text(encoding="utf-8")).get("loop", {})
    defaults = {"rt_priority": 80, "cpu": None}
    if all(have.get(k, defaults.get(k)) == v for k, v in loop.items()):
        return config
    out, in_loop, done = [], False, set()

    def missing() -> list[str]:
        return [f"{k} = {v}" for k, v in loop.items() if k not in done]

    for line in config.read_text(encoding="utf-8").splitlines():
        header = re.match(r"^\s*\[([^\]]+)\]", line)
        if header:
            if in_loop:
                out.extend(missing())
                done.update(loop)
            in_loop = header.group(1).strip() == "loop"
        elif in_loop:
            key = re.match(r"^\s*([A-Za-z_]+)\s*=", line)
            if key and key.group(1) in loop:
                line = f"{key.group(1)} = {loop[key.group(1)]}"
                done.add(key.group(1))
        out.append(line)
    if in_loop:
        out.extend(missing())
    elif len(done) < len(loop):
        out += ["", "[loop]", *missing()]
    copy = tmp / config.name
    copy.write_text("\n".join(out) + "\n", encoding="utf-8")
    got = tomllib.loads(copy.read_text(encoding="utf-8")).get("loop", {})
    if any(got.get(k) != v for k, v in loop.items()):
        raise BenchError(f"could not set {loop} in [loop] of a copy of {config}")
    return copy


def _find_stewartd() -> str:
    local = REPO / ".venv" / "bin" / "stewartd"
    if local.exists():
        return str(local)
    found = shutil.which("stewartd")
    if not found:
        raise BenchError("stewartd not found (no .venv/bin/stewartd, none on PATH): install the "
                         "project (tools/test sets up .venv)")
    return found


def _find_cyclictest() -> str:
    found = shutil.which("cyclictest") or next(
        (p for p in ("/usr/bin/cyclictest", "/usr/sbin/cyclictest", "/usr/local/bin/cyclictest")
         if os.access(p, os.X_OK)), None)
    if not found:
        raise BenchError("cyclictest not found: apt-get install rt-tests")
    return found


# ---------------------------------------------------------------------------------------------
# The flood workers (run as `bench_realtime.py --worker status|garbage --socket P`)

_stop_worker = False


def _on_term(*_):
    global _stop_worker
    _stop_worker = True


def _connect(path: str, timeout_s: float = 1.0) -> socket.socket | None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        s.connect(path)
    except OSError:
        s.close()
        return None
    return s


def worker_status(path: str, max_s: float) -> dict:
    """Pipeline ``status`` requests without waiting, read the replies as they come; reconnect
    when the daemon drops the connection."""
    from stewartd.interfaces.framing import FrameDecoder, ProtocolError, encode_frame

    res = {"kind": "status", "sent": 0, "answered": 0, "refused": {}, "connections": 0,
           "connect_failures": 0, "closed_by_daemon": 0, "bad_replies": 0, "max_in_flight": 0}
    t0 = time.monotonic()
    t_end = t0 + max_s
    said_ready = False
    next_id = 1
    while not _stop_worker and time.monotonic() < t_end:
        s = _connect(path)
        if s is None:
            res["connect_failures"] += 1
            time.sleep(0.01)
            continue
        res["connections"] += 1
        if not said_ready:
            print("ready", flush=True)
            said_ready = True
        s.setblocking(False)
        dec = FrameDecoder(1 << 24)
        out = bytearray()
        pending: deque[int] = deque()  # lengths of the frames in `out`
        partial = 0  # bytes of pending[0] already sent
        in_flight = 0
        while not _stop_worker and time.monotonic() < t_end:
            while len(out) < 32768:
                frame = encode_frame({"id": next_id, "cmd": "status"})
                next_id = next_id + 1 if next_id < 2**31 else 1
                out += frame
                pending.append(len(frame))
            r, w, _ = select.select([s], [s], [], 0.1)
            if w:
                try:
                    n = s.send(out)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError:
                    res["closed_by_daemon"] += 1
                    break
                del out[:n]
                acc = partial + n
                while pending and acc >= pending[0]:
                    acc -= pending.popleft()
                    res["sent"] += 1
                    in_flight += 1
                partial = acc
                res["max_in_flight"] = max(res["max_in_flight"], in_flight)
            if r:
                try:
                    data = s.recv(1 << 20)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    res["closed_by_daemon"] += 1
                    break
                try:
                    messages = dec.feed(data)
                except ProtocolError:
                    res["bad_replies"] += 1
                    break
                for m in messages:
                    in_flight -= 1
                    if m.get("ok") is True:
                        res["answered"] += 1
                    else:
                        err = m.get("error") if isinstance(m.get("error"), dict) else {}
                        code = str(err.get("code", "?"))
                        res["refused"][code] = res["refused"].get(code, 0) + 1
        s.close()
    if not said_ready:
        print("ready", flush=True)
    res["elapsed_s"] = time.monotonic() - t0
    return res


GARBAGE_KINDS = ("oversized", "bad_msgpack", "not_a_map", "bad_envelope", "random", "truncated")


def garbage_bytes(kind: str) -> tuple[bytes, int, bool]:
    """What to send for ``kind``: (bytes, replies expected, whether the daemon closes the
    connection after them)."""
    import msgpack

    from stewartd.interfaces.framing import encode_frame

    if kind == "oversized":  # a prefix far over max_frame_bytes, then a start of payload
        return struct.pack(">I", 16 << 20) + b"\0" * 4096, 1, True
    if kind == "bad_msgpack":  # 0xc1 is never used by msgpack
        return struct.pack(">I", 8) + b"\xc1" * 8, 1, True
    if kind == "not_a_map":
        payload = msgpack.packb([1, 2, 3])
        return struct.pack(">I", len(payload)) + payload, 1, True
    if kind == "bad_envelope":  # refused one by one, the connection stays open
        return (encode_frame({"cmd": 5}) + encode_frame({"id": 1, "cmd": "no_such_command"})
                + encode_frame({"id": 2, "cmd": "status", "args": {"bogus": 1}})), 3, False
    if kind == "random":  # a plausible length, then random bytes as the payload
        n = 16 + int.from_bytes(os.urandom(2), "big") % 496
        return struct.pack(">I", n) + os.urandom(n), 1, True
    if kind == "truncated":  # a frame cut short, then end of stream: nothing to answer
        return struct.pack(">I", 100) + b"\x81" * 10, 0, True
    raise ValueError(kind)


def worker_garbage(path: str, max_s: float, interval_s: float = 0.02) -> dict:
    """Every ``interval_s``: connect, send one kind of garbage, read the refusals until the
    daemon closes (or we have them all), disconnect."""
    from stewartd.interfaces.framing import FrameDecoder, ProtocolError

    res = {"kind": "garbage", "attempts": 0, "by_kind": {}, "refused": {}, "ok_replies": 0,
           "closed_by_daemon": 0, "no_reply": 0, "connect_failures": 0}
    t0 = time.monotonic()
    t_end = t0 + max_s
    i = 0
    print("ready", flush=True)
    while not _stop_worker and time.monotonic() < t_end:
        t_next = time.monotonic() + interval_s
        kind = GARBAGE_KINDS[i % len(GARBAGE_KINDS)]
        i += 1
        s = _connect(path)
        if s is None:
            res["connect_failures"] += 1
        else:
            res["attempts"] += 1
            res["by_kind"][kind] = res["by_kind"].get(kind, 0) + 1
            data, expected, closes = garbage_bytes(kind)
            got = 0
            try:
                s.settimeout(1.0)
                s.sendall(data)
                if kind == "truncated":
                    s.shutdown(socket.SHUT_WR)
                dec = FrameDecoder(1 << 24)
                while True:
                    chunk = s.recv(65536)
                    if not chunk:
                        res["closed_by_daemon"] += 1
                        break
                    for m in dec.feed(chunk):
                        got += 1
                        if m.get("ok") is True:
                            res["ok_replies"] += 1
                        else:
                            err = m.get("error") if isinstance(m.get("error"), dict) else {}
                            code = str(err.get("code", "?"))
                            res["refused"][code] = res["refused"].get(code, 0) + 1
                    if not closes and got >= expected:
                        break
            except TimeoutError:
                res["no_reply"] += 1
            except (OSError, ProtocolError):
                res["closed_by_daemon"] += 1
            finally:
                s.close()
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    res["elapsed_s"] = time.monotonic() - t0
    return res


def _worker_main(kind: str, path: str, max_s: float) -> int:
    signal.signal(signal.SIGTERM, _on_term)
    signal.signal(signal.SIGINT, _on_term)
    res = worker_status(path, max_s) if kind == "status" else worker_garbage(path, max_s)
    print(json.dumps(res), flush=True)
    return 0


# ---------------------------------------------------------------------------------------------
# One run


@dataclass
class Setup:
    config: Path
    cpu: int | None
    period_us: int
    priority: int
    duration_s: int
    profile: str
    hist_us: int
    startup_timeout_s: float
    stop_timeout_s: float
    stewartd: str
    cyclictest: str

    @property
    def ct_priority(self) -> int:
        return self.priority if self.cpu is None else min(self.priority + 1, 99)


def _call(sock: str, cmd: str, args: dict | None = None, timeout_s: float = 5.0) -> dict:
    from stewartd.interfaces.client import call

    return call(sock, cmd, args, timeout_s=timeout_s)


def _wait_ready_line(p: subprocess.Popen, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise BenchError(f"the {what} flood client exited with status {p.returncode} "
                             f"before it was ready")
        r, _, _ = select.select([p.stdout], [], [], 0.1)
        if r:
            line = p.stdout.readline()
            if line.strip() == "ready":
                return
            if not line:
                continue
    raise BenchError(f"the {what} flood client was not ready within {timeout_s:.0f} s")


def _start_daemon(setup: Setup, children: Children, tmp: Path, name: str):
    sock = str(tmp / f"{name}.sock")
    err_path = tmp / f"{name}-stewartd.log"
    with open(err_path, "w") as err:
        p = children.start([setup.stewartd, "--config", str(setup.config), "--backend", "sil",
                            "--socket", sock, "--clock", "realtime"],
                           cwd=str(REPO), stdin=subprocess.DEVNULL, stdout=err, stderr=err)
    t_end = time.monotonic() + setup.startup_timeout_s
    started = None
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise BenchError(f"stewartd exited with status {p.returncode} before its loop "
                             f"started; the end of its output:\n{_tail(err_path)}")
        started = next((e for e in _log_events(err_path) if e.get("event") == "loop_started"), None)
        if started:
            break
        time.sleep(0.05)
    if started is None:
        raise BenchError(f"stewartd's loop did not start within {setup.startup_timeout_s:.0f} s; "
                         f"the end of its output:\n{_tail(err_path)}")
    state = None
    while time.monotonic() < t_end:
        if p.poll() is not None:
            raise BenchError(f"stewartd exited with status {p.returncode}; the end of its "
                             f"output:\n{_tail(err_path)}")
        try:
            state = _call(sock, "status", timeout_s=2.0)["state"]
        except (OSError, RuntimeError):  # not answering yet (every Daemon* error is one)
            state = None
        if state == "STANDBY":
            return p, sock, err_path, started
        if state in ("FAULT", "ESTOP"):
            break
        time.sleep(0.02)
    raise BenchError(f"stewartd did not reach STANDBY (state {state}); the end of its "
                     f"output:\n{_tail(err_path)}")


def _window(setup: Setup, sock: str, t0: float, p: subprocess.Popen, has_stats: bool):
    """Engage, run the profile (again while time is left), until the window ends, then read the
    loop statistics. Returns them, the state changes seen ([t_s, state]), what the motion was,
    notes (refusals, failures), and where the missed deadlines came: the polls between which
    the count grew, with the states at both ends and the last command sent before."""
    from stewartd.interfaces.client import DaemonRefused

    t_end = t0 + setup.duration_s
    states: list[list] = []
    notes: list[str] = []
    runs_started = runs_done = 0
    in_run = False
    last_state = None
    engage_sent = False
    misses: list[dict] = []
    prev = (0.0, "STANDBY", 0)  # (t_s, state, missed) at the previous poll (the reset)
    last_cmd = None
    while True:
        now = time.monotonic()
        if now >= t_end:
            break
        if p.poll() is not None:
            raise BenchError(f"stewartd exited with status {p.returncode} in the window")
        try:
            st = _call(sock, "status", timeout_s=2.0)
        except (OSError, RuntimeError) as err:
            notes.append(f"status failed at {now - t0:.1f} s: {err}")
            time.sleep(min(POLL_S, max(0.0, t_end - time.monotonic())))
            continue
        state = st["state"]
        if state != last_state:
            states.append([round(now - t0, 2), state])
            last_state = state
        missed = int((st.get("loop") or {}).get("missed_deadlines", 0))
        if missed > prev[2]:
            misses.append({"from_s": round(prev[0], 2), "to_s": round(now - t0, 2),
                           "states": f"{prev[1]}->{state}" if prev[1] != state else state,
                           "missed": missed - prev[2], "after": last_cmd})
        prev = (now - t0, state, missed)
        try:
            if state == "STANDBY" and not engage_sent:
                sent = time.monotonic() - t0
                _call(sock, "engage", timeout_s=PLAN_TIMEOUT_S)
                engage_sent = True
                last_cmd = f"engage at {sent:.2f} s (answered in {time.monotonic() - t0 - sent:.2f} s)"
            elif state == "ENGAGED":
                if in_run and st.get("run") is None:
                    in_run = False
                    runs_done += 1
                if not in_run and t_end - time.monotonic() > RERUN_MARGIN_S and not st.get("busy"):
                    sent = time.monotonic() - t0
                    _call(sock, "run", {"scenario": setup.profile}, timeout_s=PLAN_TIMEOUT_S)
                    last_cmd = f"run at {sent:.2f} s (answered in {time.monotonic() - t0 - sent:.2f} s)"
                    in_run = True
                    runs_started += 1
        except DaemonRefused as err:
            notes.append(f"refused at {now - t0:.1f} s: {err}")
        time.sleep(min(POLL_S, max(0.0, t_end - time.monotonic())))
    stats = _call(sock, "stats") if has_stats else _call(sock, "status")["loop"]
    now = time.monotonic() - t0
    if stats["missed_deadlines"] > prev[2]:
        misses.append({"from_s": round(prev[0], 2), "to_s": round(now, 2), "states": prev[1],
                       "missed": stats["missed_deadlines"] - prev[2], "after": last_cmd})
    if in_run:
        motion = f"engage, {setup.profile} x{runs_started} ({runs_done} done)"
    elif runs_started:
        motion = f"engage, {setup.profile} x{runs_started}"
    elif engage_sent:
        motion = "engage"
    else:
        motion = "none"
    if notes:
        motion += f"; {len(notes)} note(s)"
    return stats, states, motion, notes, misses


def run_once(setup: Setup, name: str, flood: bool, tmp: Path) -> dict:
    from stewartd.interfaces.client import DaemonRefused
    from stewartd.interfaces.messages import COMMANDS

    children = Children()
    result: dict = {"name": name, "flood": None}
    p = sock = None
    try:
        _say(f"{name}: starting stewartd")
        p, sock, err_path, started = _start_daemon(setup, children, tmp, name.replace(" ", "-"))
        result["sched"] = started.get("sched")
        result["mlockall"] = started.get("mlockall")
        result["cpu"] = started.get("cpu")
        if setup.cpu is not None and started.get("cpu") != setup.cpu:
            _say(f"warning: stewartd's loop is not pinned to CPU {setup.cpu}: {started.get('cpu')}")
        if started.get("sched") != f"SCHED_FIFO {setup.priority}":
            _say(f"warning: stewartd's loop runs {started.get('sched')}, not SCHED_FIFO "
                 f"{setup.priority}")
        workers = []
        if flood:
            for kind in ("status", "garbage"):
                w = children.start([sys.executable, str(Path(__file__).resolve()), "--worker", kind,
                                    "--socket", sock, "--max-seconds", str(setup.duration_s + 120)],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
                workers.append((kind, w))
            for kind, w in workers:
                _wait_ready_line(w, 60.0, kind)
        ct_out = tmp / f"{name.replace(' ', '-')}-cyclictest.txt"
        with open(ct_out, "w") as f:
            ct = children.start([setup.cyclictest, "-m", "-p", str(setup.ct_priority), "-i",
                                 str(setup.period_us), "-t", "1", "-D", str(setup.duration_s),
                                 "-q", "-h", str(setup.hist_us), f"--spike={setup.period_us}",
                                 "--spike-nodes=100000"]
                                + (["-a", str(setup.cpu)] if setup.cpu is not None else []),
                                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT)
        t0 = time.monotonic()
        ticks0 = cpu_ticks()
        has_stats = "stats" in COMMANDS
        if has_stats:
            try:
                _call(sock, "stats", {"reset": True})
            except DaemonRefused as err:
                if err.code != "unknown_command":
                    raise
                has_stats = False
        result["window_from"] = "stats reset" if has_stats else "daemon start"
        _say(f"{name}: window of {setup.duration_s} s"
             + (" with the flood" if flood else "") + f" (statistics from the {result['window_from']})")
        stats, states, motion, notes, misses = _window(setup, sock, t0, p, has_stats)
        result["window_s"] = time.monotonic() - t0
        ticks1 = cpu_ticks()
        if ticks0 and ticks1 and ticks1[1] > ticks0[1]:
            result["steal_pct"] = 100.0 * (ticks1[0] - ticks0[0]) / (ticks1[1] - ticks0[1])
        status = _call(sock, "status")
        if flood:
            result["flood"] = {}
            for kind, w in workers:
                children.stop(w, signal.SIGTERM, timeout_s=5.0)
                out = w.stdout.read() if w.stdout else ""
                lines = [ln for ln in out.splitlines() if ln.startswith("{")]
                result["flood"][kind] = json.loads(lines[-1]) if lines else {"error": "no result"}
        try:
            ct.wait(max(5.0, setup.duration_s + t0 + 10 - time.monotonic()))
        except subprocess.TimeoutExpired:
            raise BenchError(f"cyclictest did not end; its output:\n{_tail(ct_out)}") from None
        text = ct_out.read_text(errors="replace")
        if ct.returncode != 0 or "# Histogram" not in text:
            raise BenchError(f"cyclictest failed (status {ct.returncode}); its output:\n"
                             f"{_tail(ct_out)}")
        hist = parse_cyclictest_histogram(text)
        result["daemon"] = daemon_figures(stats)
        result["daemon"]["state_at_end"] = status["state"]
        result["daemon"]["faults"] = [
            {"code": f.get("code"), "message": f.get("message"), "t_s": f.get("time_s")}
            for f in (status.get("fault_history") or status.get("faults") or [])]
        result["cyclictest"] = cyclictest_figures(hist, setup.period_us)
        result["verdicts"] = verdicts(result["daemon"], result["cyclictest"])
        result["states"] = states
        result["motion"] = motion
        result["notes"] = notes
        result["misses"] = misses
        result["miss_correlation"] = correlate_misses(misses, parse_cyclictest_spikes(text), t0)
        # stop: estop (so that it does not park for ~20 s), then SIGTERM
        try:
            _call(sock, "estop")
        except (OSError, RuntimeError) as err:
            result["notes"].append(f"estop failed: {err}")
        took = children.stop(p, signal.SIGTERM, timeout_s=setup.stop_timeout_s)
        result["daemon"]["exit"] = {"seconds": took, "status": p.returncode,
                                    "killed": took is None}
        if took is None:
            result["notes"].append(f"stewartd did not exit within {setup.stop_timeout_s:.0f} s of "
                                   f"SIGTERM (after estop): killed")
        elif p.returncode != 0:
            result["notes"].append(f"stewartd exited with status {p.returncode}")
        events = _log_events(err_path)
        result["daemon"]["log_warnings"] = [
            {k: v for k, v in e.items() if k != "timestamp"} for e in events
            if e.get("level") in ("warning", "error", "critical")][:20]
        return result
    finally:
        if p is not None and p.poll() is None:  # an error on the way: estop, so that SIGTERM
            try:                                 # does not park for ~20 s
                _call(sock, "estop", timeout_s=1.0)
            except (OSError, RuntimeError):
                pass
        children.cleanup()


# ---------------------------------------------------------------------------------------------


def _finite(obj):
    """``obj`` with the non-finite floats (a percentile among the overflows) as ``None``, for
    strict JSON."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=int, default=60, metavar="S",
                        help="seconds of each run's window (default 60)")
    parser.add_argument("--config", default=str(REPO / "config" / "motion-bed.toml"),
                        help="rig file (default config/motion-bed.toml)")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--no-flood", action="store_true", help="only the run without the flood")
    which.add_argument("--flood-only", action="store_true", help="only the run with the flood")
    parser.add_argument("--priority", type=int, default=80,
                        help="SCHED_FIFO priority of the daemon's loop and cyclictest (default 80)")
    parser.add_argument("--cpu", type=int, metavar="N",
                        help="pin the daemon's loop ([loop] cpu) and cyclictest (-a N) to CPU N; "
                             "cyclictest then runs one priority above the daemon, so that it "
                             "preempts a cycle for its few us instead of queueing behind it")
    parser.add_argument("--profile", default="paper-angular",
                        help="built-in scenario run in the window (default paper-angular)")
    parser.add_argument("--hist-us", type=int, default=10000,
                        help="cyclictest's histogram range in us (default 10000)")
    parser.add_argument("--startup-timeout", type=float, default=180.0,
                        help="seconds for the daemon to reach STANDBY (numba compiles on a first run)")
    parser.add_argument("--stop-timeout", type=float, default=15.0,
                        help="seconds for the daemon to exit after estop and SIGTERM")
    parser.add_argument("--json", nargs="?", const="-", metavar="OUT",
                        help="print the results as JSON instead of the table; with OUT, write "
                             "them to OUT and print the table")
    parser.add_argument("--keep-temp", action="store_true",
                        help="keep the temporary directory (logs, cyclictest output)")
    parser.add_argument("--worker", choices=("status", "garbage"), help=argparse.SUPPRESS)
    parser.add_argument("--socket", help=argparse.SUPPRESS)
    parser.add_argument("--max-seconds", type=float, default=600.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        return _worker_main(args.worker, args.socket, args.max_seconds)

    try:
        import stewartd.interfaces.unix_socket  # noqa: F401
    except ImportError as err:
        print(f"bench_realtime: cannot import stewartd ({err}): run it with the project's "
              f"interpreter, .venv/bin/python tools/bench_realtime.py", file=sys.stderr)
        return 2
    if args.duration < 1:
        parser.error("--duration must be at least 1 s")
    if not 1 <= args.priority <= 99:
        parser.error("--priority must be within 1..99")

    def _interrupted(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _interrupted)  # a kill of the bench cleans up like Ctrl-C
    tmp = Path(tempfile.mkdtemp(prefix="bench-realtime-"))
    try:
        cyclictest = _find_cyclictest()
        config = Path(args.config).resolve()
        if not config.is_file():
            raise BenchError(f"no rig file at {config}")
        try:
            rate = tomllib.loads(config.read_text(encoding="utf-8")).get("loop", {}).get("rate_hz")
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise BenchError(f"cannot read the rig file {config}: {err}") from None
        if not rate:
            raise BenchError(f"{config} has no [loop] rate_hz")
        period_us = round(1e6 / float(rate))
        if os.geteuid() != 0:
            _say("warning: not root: SCHED_FIFO and mlockall will likely be refused")
        loop = {"rt_priority": args.priority}
        if args.cpu is not None:
            if args.cpu not in os.sched_getaffinity(0):
                raise BenchError(f"CPU {args.cpu} is not one this process may run on "
                                 f"({sorted(os.sched_getaffinity(0))})")
            loop["cpu"] = args.cpu
        setup = Setup(config=rig_copy(config, tmp, loop), cpu=args.cpu,
                      period_us=period_us, priority=args.priority, duration_s=args.duration,
                      profile=args.profile, hist_us=args.hist_us,
                      startup_timeout_s=args.startup_timeout, stop_timeout_s=args.stop_timeout,
                      stewartd=_find_stewartd(), cyclictest=cyclictest)
        plan = ([("no flood", False)] if args.no_flood else [("flood", True)] if args.flood_only
                else [("no flood", False), ("flood", True)])
        runs = []
        for name, flood in plan:
            runs.append(run_once(setup, name, flood, tmp))
            _say(f"{name}: done")
        results = {"meta": {"config": os.path.relpath(config, Path.cwd()), "period_us": period_us,
                            "priority": args.priority, "duration_s": args.duration,
                            "cpu": args.cpu, "cyclictest_priority": setup.ct_priority,
                            "cpus": os.cpu_count(), "kernel": os.uname().release,
                            "cyclictest": cyclictest, "temp": str(tmp) if args.keep_temp else None},
                   "runs": runs}
    except BenchError as err:
        print(f"bench_realtime: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bench_realtime: interrupted", file=sys.stderr)
        return 2
    finally:
        if args.keep_temp:
            _say(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    if args.json:
        text = json.dumps(_finite(results), indent=2, default=str)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
    if not args.json or args.json != "-":
        print(format_table(results))
        for r in runs:
            for note in r.get("notes", []):
                print(f"note ({r['name']}): {note}")
            for m in sorted(r.get("misses", []), key=lambda m: -m["missed"])[:5]:
                late = m.get("cyclictest_late_us")
                print(f"missed ({r['name']}): {m['missed']} between {m['from_s']} and {m['to_s']} s "
                      f"({m['states']}" + (f", after {m['after']}" if m["after"] else "") + "); "
                      + (f"cyclictest late then by {', '.join(map(str, late[:5]))}"
                         + (f" ... ({len(late)} wake-ups)" if len(late) > 5 else "") + " us"
                         if late else "cyclictest on time then"))
            for w in r["daemon"].get("log_warnings", []):
                print(f"daemon log ({r['name']}): {json.dumps(w)}")
    return 0 if all(r["verdicts"]["all_ok"] for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
