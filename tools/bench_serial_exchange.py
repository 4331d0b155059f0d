#!/usr/bin/env python3
"""The serial board's exchange on its emulated link: what one cycle's write and read cost the
loop, and how old the sample is.

Usage: python tools/bench_serial_exchange.py [--config FILE] [--cycles N] [--baud-rate B]
                                             [--usb-latency-ms MS] [--json OUT]

The driver (hal.serial.board.SerialBoard) against the board emulator (hal.serial.emulator, in
a thread of this process, SCHED_FIFO when permitted) on a pseudo-terminal paced at the baud
rate and the USB latency timer, at the rig's loop rate: each cycle writes a command and reads
the newest sample, as the loop does. Reports the write and read times (the read's wait for the
pipelined sample included), the late cycles (no new sample within the read timeout), and the
sample's age in cycles (commands sent minus the sample's sequence number: the board answers
each command with one sample), against the link budget's (hal.links).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hal.base import BoardTimeout  # noqa: E402
from hal.links import serial_budget  # noqa: E402
from hal.serial.board import SerialBoard  # noqa: E402
from hal.serial.emulator import BoardEmulator  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/motion-bed.toml")
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--baud-rate", type=int)
    ap.add_argument("--usb-latency-ms", type=float)
    ap.add_argument("--json")
    args = ap.parse_args()
    rig = load_rig(args.config)
    latency = (rig.board.serial.usb_latency_s if args.usb_latency_ms is None
               else args.usb_latency_ms / 1e3)
    baud = args.baud_rate or rig.board.serial.baud_rate
    emu = BoardEmulator(rig, baud_rate=baud, usb_latency_s=latency)
    stop = threading.Event()

    def serve():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(70))
        except (OSError, AttributeError):
            pass
        emu.run(stop)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    board = SerialBoard(rig, device=emu.device, baud_rate=baud)
    board.configure()
    board.activate()
    period = 1.0 / rig.loop.rate_hz
    null = emu.plant.null_bias_v()
    writes, reads, ages = [], [], []
    late = 0
    next_t = time.monotonic()
    for _ in range(args.cycles):
        next_t += period
        t0 = time.perf_counter()
        board.write(null)
        t1 = time.perf_counter()
        try:
            board.read()
            ages.append((board._seq_out - board._last_seq) & 0xFFFF)
        except BoardTimeout:
            late += 1
        t2 = time.perf_counter()
        writes.append(t1 - t0)
        reads.append(t2 - t1)
        time.sleep(max(0.0, next_t - time.monotonic()))
    stop.set()
    t.join(5)
    board.close()
    budget = serial_budget(rig.channel_layout.count, baud, rig.loop.rate_hz, latency)
    w, r, a = np.array(writes) * 1e6, np.array(reads) * 1e6, np.array(ages)
    out = {"config": args.config, "baud_rate": baud, "usb_latency_ms": latency * 1e3,
           "cycles": args.cycles, "write_us": {"p50": float(np.percentile(w, 50)), "p99": float(np.percentile(w, 99))},
           "read_us": {"p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99))},
           "late_cycles": late, "sample_age_cycles": {str(k): int((a == k).sum()) for k in np.unique(a)},
           "budget_sample_age_cycles": budget.sample_delay_cycles, "link_errors": board.link_errors}
    print(f"{args.config}: {baud} baud, USB latency {latency * 1e3:g} ms, {args.cycles} cycles at "
          f"{rig.loop.rate_hz:g} Hz")
    print(f"write p50 {out['write_us']['p50']:.0f} us, p99 {out['write_us']['p99']:.0f} us; read "
          f"(its wait included) p50 {out['read_us']['p50']:.0f} us, p99 {out['read_us']['p99']:.0f} us")
    print(f"late cycles {late} ({100 * late / args.cycles:.2f} %); sample age in cycles "
          f"{out['sample_age_cycles']} (the link budget: {budget.sample_delay_cycles}); link errors "
          f"{board.link_errors}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
