#!/usr/bin/env python3
"""The bare Python loop: the daemon's clock with nothing in the cycle, beside cyclictest.

The daemon issue's missed-deadline target is "under 0.1 % (or no more than the bare loop
misses)". This measures that bare loop on this machine, in the same run as cyclictest at the
same priority and period: absolute ``clock_nanosleep`` deadlines, SCHED_FIFO, mlockall,
``/dev/cpu_dma_latency`` 0 (``stewartd.runtime.daemon.try_realtime``, ``sleep_until_ns``), overruns
skipped and counted as the daemon does, and an empty cycle.

    .venv/bin/python tools/bench_bare_loop.py [--duration 60] [--priority 80]
"""

from __future__ import annotations

import argparse
import gc
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench_realtime import parse_cyclictest_histogram  # noqa: E402

from stewartd.runtime.daemon import Histogram, sleep_until_ns, try_realtime  # noqa: E402


def bare_loop(duration_s: float, period_ns: int = 1_000_000, busy_ns: int = 0) -> dict:
    lateness = Histogram()
    missed = cycles = 0
    gc.collect()
    gc.freeze()
    gc.disable()
    next_ns = time.monotonic_ns() + period_ns
    end_ns = next_ns + int(duration_s * 1e9)
    while next_ns < end_ns:
        sleep_until_ns(next_ns)
        wake = time.monotonic_ns()
        lateness.add(max(wake - next_ns, 0) / 1e9)
        cycles += 1
        while busy_ns and time.monotonic_ns() - wake < busy_ns:
            pass  # a cycle's worth of work (--busy-us), without touching memory
        next_ns += period_ns
        now = time.monotonic_ns()
        if now > next_ns:
            skipped = (now - next_ns) // period_ns + 1
            missed += int(skipped)
            next_ns += skipped * period_ns
    gc.enable()
    return {"cycles": cycles, "missed": missed, "lateness_p50_us": lateness.percentile(50) * 1e6,
            "lateness_p99_us": lateness.percentile(99) * 1e6, "lateness_max_us": lateness.max * 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=int, default=60)
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--busy-us", type=int, default=0,
                    help="spin this long in each cycle (the daemon's cycle and slack work: ~150)")
    args = ap.parse_args(argv)
    ct = shutil.which("cyclictest")
    if ct is None:
        print("bench_bare_loop: cyclictest not found (apt-get install rt-tests)", file=sys.stderr)
        return 2
    proc = subprocess.Popen([ct, "-m", "-p", str(args.priority), "-i", "1000", "-t", "1", "-D",
                             str(args.duration), "-q", "-h", "10000"], stdout=subprocess.PIPE, text=True)
    got = try_realtime(args.priority, None)
    bare = bare_loop(args.duration, busy_ns=args.busy_us * 1000)
    out, _ = proc.communicate(timeout=args.duration + 30)
    hist = parse_cyclictest_histogram(out)
    ct_p99 = hist.percentile(99)
    print(f"bare Python loop, {args.duration} s at 1 kHz, {args.busy_us} us busy a cycle, {got}")
    print(f"  bare loop:  {bare['cycles']} cycles, missed {bare['missed']} "
          f"({100 * bare['missed'] / max(bare['cycles'] + bare['missed'], 1):.3f} %), lateness p50/p99/max "
          f"{bare['lateness_p50_us']:.0f} / {bare['lateness_p99_us']:.0f} / {bare['lateness_max_us']:.0f} us")
    print(f"  cyclictest: lateness p99 {ct_p99:.0f} us, max {hist.maximum():.0f} us, missed periods "
          f"{hist.missed_periods(1000)}")
    print(f"  ratio of lateness p99s: {bare['lateness_p99_us'] / ct_p99:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
