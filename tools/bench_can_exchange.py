#!/usr/bin/env python3
"""The CAN board's exchange on its emulated bus: what one cycle's write and read cost the loop.

Usage: python tools/bench_can_exchange.py [--config FILE] [--transport slcan|virtual]
                                          [--rate-hz HZ] [--cycles N] [--json OUT]

The driver (hal.can.board.CanBoard, python-can) against the CAN board emulator
(hal.can.emulator) with the bus paced at the rig file's bitrate: ``slcan``, the emulator a
separate process (tools/board-emulator --transport slcan) behind an SLCAN adapter on a
pseudo-terminal and python-can's own slcan interface on this side; ``virtual``, the emulator
in a thread of this process on python-can's virtual bus (its frames cost a queue, not a serial
line: what python-can itself costs, with the emulator's thread sharing the interpreter). Each
cycle reads the sample its last write triggered, then writes the command and the next trigger,
at the loop rate (``--rate-hz`` overrides the rig file's). Reports the read (its wait
included) and write times, the late cycles, and the link budget (hal.links.can_budget) beside.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from hal.base import BoardTimeout  # noqa: E402
from hal.can.board import CanBoard  # noqa: E402
from hal.links import can_budget  # noqa: E402
from stewartd.rig.loader import load_rig  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="config/motion-bed.toml")
    ap.add_argument("--transport", choices=("slcan", "virtual"), default="slcan")
    ap.add_argument("--rate-hz", type=float)
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--json")
    args = ap.parse_args()
    overrides = [f"loop.rate_hz={args.rate_hz}"] if args.rate_hz else None
    rig = load_rig(args.config, overrides)
    work = Path(tempfile.mkdtemp(prefix="bench-can."))
    emu_proc = stop = thread = None
    if args.transport == "slcan":
        cfg = work / "rig.toml"
        text = (REPO / args.config).read_text()
        if args.rate_hz:
            import re

            text = re.sub(r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {args.rate_hz}", text, count=1)
        cfg.write_text(text)
        emu_proc = subprocess.Popen([sys.executable, str(REPO / "tools/board-emulator"), "--config",
                                     str(cfg), "--transport", "slcan"], cwd=REPO,
                                    stdout=subprocess.PIPE, text=True)
        device = emu_proc.stdout.readline().split(": ", 1)[1].strip()
        emu_proc.stdout.readline()
        board = CanBoard(rig, interface="slcan", device=device)
    else:
        from hal.can.emulator import CanBoardEmulator

        emu = CanBoardEmulator(rig, transport="virtual", channel="bench-can")
        stop = threading.Event()
        thread = threading.Thread(target=emu.run, args=(stop,), daemon=True)
        thread.start()
        board = CanBoard(rig, interface="virtual", device="bench-can")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        rt = "SCHED_FIFO 80"
    except (OSError, AttributeError):
        rt = "no realtime priority"
    board.configure()
    board.activate()
    period = 1.0 / rig.loop.rate_hz
    null = np.zeros(6)
    writes, reads = [], []
    late = 0
    next_t = time.monotonic()
    for _ in range(args.cycles):
        next_t += period
        t0 = time.perf_counter()
        try:
            board.read()
        except BoardTimeout:
            late += 1
        t1 = time.perf_counter()
        board.write(null)
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        writes.append(t2 - t1)
        time.sleep(max(0.0, next_t - time.monotonic()))
    board.close()
    if emu_proc is not None:
        emu_proc.terminate()
        emu_proc.wait(10)
    if stop is not None:
        stop.set()
        thread.join(5)
    c = rig.board.can
    budget = can_budget(rig.channel_layout.count, c.bitrate, rig.loop.rate_hz)
    w, r = np.array(writes) * 1e6, np.array(reads) * 1e6
    out = {"config": args.config, "transport": args.transport, "rate_hz": rig.loop.rate_hz,
           "bitrate": c.bitrate, "cycles": args.cycles, "priority": rt,
           "write_us": {"p50": float(np.percentile(w, 50)), "p99": float(np.percentile(w, 99))},
           "read_us": {"p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99))},
           "late_cycles": late, "bus_load": budget.load, "bus_time_us": budget.detail["bus_time_s"] * 1e6,
           "link_errors": board.link_errors}
    print(f"{args.config}: CAN {c.bitrate // 1000} kbit/s over {args.transport}, {args.cycles} "
          f"cycles at {rig.loop.rate_hz:g} Hz ({rt})")
    print(f"read (its wait included) p50 {out['read_us']['p50']:.0f} us, p99 {out['read_us']['p99']:.0f} us; "
          f"write p50 {out['write_us']['p50']:.0f} us, p99 {out['write_us']['p99']:.0f} us")
    print(f"late cycles {late} ({100 * late / args.cycles:.2f} %); the bus: "
          f"{out['bus_time_us']:.0f} us a cycle, load {100 * budget.load:.1f} %; link errors {board.link_errors}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
